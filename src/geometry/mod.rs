//! Point clouds, cameras, SE(3), grid subsampling, spatial search and the KPConv graph pyramid.
