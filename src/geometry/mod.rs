//! Meshes, UV unwrapping, the BVH, cameras and ray casting.
