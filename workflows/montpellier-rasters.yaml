# Montpellier tile 77055_627760 from its rasters, read in place from ../shared/data/montpellier
# (what the files are: that folder's README); TWIN_SHARED_DATA overrides the folder.
name: montpellier-rasters
inputs:
  orthophoto: ${TWIN_SHARED_DATA:-../../shared/data}/montpellier/ortho_rgb_77055_627760_20cm.tif
  nir: ${TWIN_SHARED_DATA:-../../shared/data}/montpellier/ortho_irc_77055_627760_20cm.tif
  nir_band: 1
  dsm: ${TWIN_SHARED_DATA:-../../shared/data}/montpellier/reference/dsm_77055_627760_50cm.tif
  dtm: ${TWIN_SHARED_DATA:-../../shared/data}/montpellier/reference/dtm_77055_627760_50cm.tif
grid:
  resolution_m: 0.2  # the orthophoto's GSD, not the DSM's 0.5 m
tiling:
  tile_size_m: 25.0
  overlap_m: 4.0
stages:
  export:
    geoid_grid: egm96_15.gtx  # heights are orthometric (IGN69); see docs/export.md
output: ../out/montpellier-rasters
