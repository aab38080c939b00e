"""One module per pipeline stage, each a plain function from arrays to arrays."""
