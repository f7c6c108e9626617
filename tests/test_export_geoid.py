"""Heights in ECEF: geoid conversion, explicit acceptance, refusal (pipeline.export.geoid)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import UserInputError
from pipeline.export import ExportParams, GeoidRequiredError, resolve_height_model

EGM96 = Path("/usr/share/proj/egm96_15.gtx")
needs_egm96 = pytest.mark.skipif(
    not EGM96.is_file() and not os.environ.get("CI"),  # CI installs it: never skip there
    reason="EGM96 grid absent: apt-get install -y proj-data",
)


def test_orthometric_without_geoid_fails_with_howto():
    with pytest.raises(GeoidRequiredError) as exc:
        resolve_height_model("EPSG:5709", ExportParams())
    msg = str(exc.value)
    assert "geoid_grid" in msg and "proj-data" in msg and "accept_orthometric" in msg
    assert "EPSG:5709" in msg


def test_unstated_datum_is_not_taken_for_ellipsoidal():
    with pytest.raises(GeoidRequiredError, match="not stated"):
        resolve_height_model(None, ExportParams())


def test_explicit_acceptance_is_recorded():
    m = resolve_height_model("KGD2002", ExportParams(accept_orthometric=True))
    assert m.in_ecef == "orthometric-unconverted" and m.geoid is None
    assert m.to_ellipsoidal([127.0], [37.5], [10.0]).tolist() == [10.0]


@pytest.mark.parametrize("datum", ["ellipsoidal", "EPSG:4979"])
def test_ellipsoidal_heights_pass_through(datum):
    m = resolve_height_model(datum, ExportParams())
    assert m.in_ecef == "ellipsoidal" and m.input_ref == "ellipsoidal"


def test_missing_grid_is_a_user_error(tmp_path):
    with pytest.raises(UserInputError, match="geoid grid not found"):
        resolve_height_model("NAP", ExportParams(geoid_grid=tmp_path / "nope.gtx"))


@needs_egm96
def test_egm96_conversion_round_trips():
    m = resolve_height_model("KGD2002", ExportParams(geoid_grid=EGM96))
    assert m.in_ecef == "orthometric-converted" and m.geoid_model == "egm96_15"
    h = m.to_ellipsoidal([127.0, 4.9], [37.5, 52.0], [10.0, 0.0])
    # EGM96 undulation: about +23 m in central Korea, +43 m in the Netherlands.
    assert 20 < h[0] - 10.0 < 27 and 40 < h[1] < 46
    assert np.allclose(m.to_input([127.0, 4.9], [37.5, 52.0], h), [10.0, 0.0], atol=1e-6)
