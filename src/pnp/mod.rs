//! Native perspective-n-point: P3P, EPnP, reprojection refinement and RANSAC.
