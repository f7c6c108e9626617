# Delft (the Netherlands): AHN3 LAZ and BGT records read in place from ../shared/data/delft
# (its README gives sources, licences and quirks); override the folder with TWIN_SHARED_DATA.
name: delft
inputs:
  point_clouds:
    - ${TWIN_SHARED_DATA:-../../shared/data}/delft/ahn3_cropped_1.laz
    - ${TWIN_SHARED_DATA:-../../shared/data}/delft/ahn3_cropped_2.laz
  records: ${TWIN_SHARED_DATA:-../../shared/data}/delft/bgt_pand.sqlite
crs: EPSG:7415            # RD New + NAP heights; the files state no CRS
grid:
  resolution_m: 0.5
tiling:
  tile_size_m: 100.0
  overlap_m: 10.0
stages:
  export:
    # NAP heights are orthometric; ECEF needs ellipsoidal ones. EGM96 (Debian proj-data, on PROJ's
    # search path) approximates the national geoid to within about a metre; give the
    # national grid here when you have it.
    geoid_grid: egm96_15.gtx
output: ../out/delft
