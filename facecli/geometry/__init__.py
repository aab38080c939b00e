"""Pure math on arrays: thin-plate splines, Procrustes, closest points, mesh operations."""
