# Montpellier (France): orthophoto and LAZ tiles read in place from ../shared/data/montpellier
# (its README gives sources, licences and quirks); override the folder with TWIN_SHARED_DATA.
# The grid is IGN's 0.5 m grid (cells centred on multiples of 0.5 m), so our DSM/DTM compare
# cell by cell with the folder's reference/ rasters.
name: montpellier
inputs:
  orthophoto: ${TWIN_SHARED_DATA:-../../shared/data}/montpellier/ortho_rgb_77055_627760_20cm.tif
  # the colour-infrared BD ORTHO of the same flight (bands NIR, red, green): the NDVI gate
  nir: ${TWIN_SHARED_DATA:-../../shared/data}/montpellier/ortho_irc_77055_627760_20cm.tif
  nir_band: 1
  point_clouds:
    - ${TWIN_SHARED_DATA:-../../shared/data}/montpellier/test_data_*_LA93_IGN69.laz
crs: EPSG:2154+5720     # Lambert-93 + NGF-IGN69 heights
grid:
  resolution_m: 0.5
  origin_m: [0.25, 0.25]
tiling:
  tile_size_m: 25.0
  overlap_m: 4.0
stages:
  export:
    # IGN69 heights are orthometric; ECEF needs ellipsoidal ones. EGM96 (Debian proj-data, on PROJ's
    # search path) approximates the national geoid to within about a metre; give the
    # national grid here when you have it.
    geoid_grid: egm96_15.gtx
output: ../out/montpellier
