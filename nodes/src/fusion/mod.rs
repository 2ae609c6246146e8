//! Point-cloud producing nodes.
