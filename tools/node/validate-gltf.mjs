// Validate glTF/GLB files with the Khronos glTF Validator; print one JSON report per file.
// Usage: node validate-gltf.mjs FILE... ; exit 0 always unless a file cannot be read
// (the caller reads report.issues.numErrors).
import { readFile } from "node:fs/promises";
import path from "node:path";
import validator from "gltf-validator";

const reports = {};
for (const file of process.argv.slice(2)) {
  const bytes = new Uint8Array(await readFile(file));
  const dir = path.dirname(file);
  reports[file] = await validator.validateBytes(bytes, {
    uri: path.basename(file),
    maxIssues: 0, // no limit
    externalResourceFunction: async (uri) =>
      new Uint8Array(await readFile(path.resolve(dir, decodeURIComponent(uri)))),
  });
}
process.stdout.write(JSON.stringify(reports));
