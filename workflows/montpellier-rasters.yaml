# Montpellier (France), IGN tile 77055_627760: the real BD ORTHO image at 0.2 m (a non-authority
# WKT equivalent to Lambert-93, nodata 255) with IGN's own 0.5 m DSM and DTM (EPSG:2154, IGN69).
# Data: ../shared/data/montpellier (IGNF, MIT / Etalab 2.0); override with TWIN_SHARED_DATA.
name: montpellier-rasters
inputs:
  orthophoto: ${TWIN_SHARED_DATA:-../../shared/data}/montpellier/ortho_rgb_77055_627760_20cm.tif
  # the colour-infrared BD ORTHO of the same flight (bands NIR, red, green): the NDVI gate
  nir: ${TWIN_SHARED_DATA:-../../shared/data}/montpellier/ortho_irc_77055_627760_20cm.tif
  nir_band: 1
  dsm: ${TWIN_SHARED_DATA:-../../shared/data}/montpellier/reference/dsm_77055_627760_50cm.tif
  dtm: ${TWIN_SHARED_DATA:-../../shared/data}/montpellier/reference/dtm_77055_627760_50cm.tif
crs: EPSG:2154
grid:
  resolution_m: 0.2
tiling:
  tile_size_m: 25.0
  overlap_m: 4.0
stages:
  export:
    # IGN69 heights are orthometric; ECEF needs ellipsoidal ones. EGM96 (Debian proj-data, on PROJ's
    # search path) approximates the national geoid to within about a metre; give the
    # national grid here when you have it.
    geoid_grid: egm96_15.gtx
output: ../out/montpellier-rasters
