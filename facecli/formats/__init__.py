"""Everything that crosses a file boundary: meshes, landmarks, images and NPZ archives."""
