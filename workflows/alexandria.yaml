# Alexandria, Virginia (USA): real 2 m DSM and DTM (EPSG:26918) with building records.
# Data: ../shared/data/alexandria (opengeos/data, MIT); override the folder with TWIN_SHARED_DATA.
name: alexandria
inputs:
  dsm: ${TWIN_SHARED_DATA:-../../shared/data}/alexandria/dsm.tif
  dtm: ${TWIN_SHARED_DATA:-../../shared/data}/alexandria/dtm.tif
  records: ${TWIN_SHARED_DATA:-../../shared/data}/alexandria/buildings.geojson
tiling:
  tile_size_m: 200.0
  overlap_m: 10.0
output: ../out/alexandria
