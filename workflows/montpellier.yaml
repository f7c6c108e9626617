# Montpellier from its LAZ tiles and orthophotos, read in place from ../shared/data/montpellier
# (what the files are: that folder's README); TWIN_SHARED_DATA overrides the folder.
name: montpellier
inputs:
  orthophoto: ${TWIN_SHARED_DATA:-../../shared/data}/montpellier/ortho_rgb_77055_627760_20cm.tif
  nir: ${TWIN_SHARED_DATA:-../../shared/data}/montpellier/ortho_irc_77055_627760_20cm.tif
  nir_band: 1
  point_clouds:
    - ${TWIN_SHARED_DATA:-../../shared/data}/montpellier/test_data_*_LA93_IGN69.laz
crs: EPSG:2154+5720  # Lambert-93 + IGN69: the LAZ state no vertical datum
grid:
  resolution_m: 0.5
  origin_m: [0.25, 0.25]  # IGN's grid, so DSM/DTM compare cell by cell with reference/
tiling:
  tile_size_m: 25.0
  overlap_m: 4.0
stages:
  export:
    geoid_grid: egm96_15.gtx  # heights are orthometric (IGN69); see docs/export.md
output: ../out/montpellier
