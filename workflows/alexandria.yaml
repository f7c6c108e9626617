# Alexandria (USA): DSM, DTM and building records read in place from ../shared/data/alexandria
# (its README gives sources, licences and quirks); override the folder with TWIN_SHARED_DATA.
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
    # NAVD88 heights (EPSG:26918 states none) are orthometric; ECEF needs ellipsoidal ones. EGM96 (Debian proj-data, on PROJ's
    # search path) approximates the national geoid to within about a metre; give the
    # national grid here when you have it.
    geoid_grid: egm96_15.gtx
output: ../out/alexandria
