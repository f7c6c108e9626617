# Alexandria, read in place from ../shared/data/alexandria (what the files are: that folder's
# README); TWIN_SHARED_DATA overrides the folder.
name: alexandria
inputs:
  dsm: ${TWIN_SHARED_DATA:-../../shared/data}/alexandria/dsm.tif
  dtm: ${TWIN_SHARED_DATA:-../../shared/data}/alexandria/dtm.tif
  records: ${TWIN_SHARED_DATA:-../../shared/data}/alexandria/buildings.geojson
tiling:
  tile_size_m: 200.0
  overlap_m: 10.0
stages:
  export:
    geoid_grid: egm96_15.gtx  # heights are orthometric (NAVD88); see docs/export.md
output: ../out/alexandria
