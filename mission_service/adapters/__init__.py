"""Adapters: files, MAVLink, Zenoh, geodesy. The pure core never imports them.

``PROJ_DEBUG=0`` (unless set): GDAL's PROJ (inside libgeotiff) would print its errors on a
malformed GeoTIFF straight to stderr, around the one line of a refused input; PROJ reads it when
GDAL starts, so it is set here, before any adapter imports rasterio. pyproj logs through Python.
"""

import os

os.environ.setdefault("PROJ_DEBUG", "0")
