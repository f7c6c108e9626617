# Delft, read in place from ../shared/data/delft (what the files are: that folder's README);
# TWIN_SHARED_DATA overrides the folder.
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
    geoid_grid: egm96_15.gtx  # heights are orthometric (NAP); see docs/export.md
output: ../out/delft
