# Montpellier (France), tile 77055_627760: orthophoto and IGN's reference DSM/DTM read in place
# from ../shared/data/montpellier (its README gives sources, licences and quirks); override the
# folder with TWIN_SHARED_DATA.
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
