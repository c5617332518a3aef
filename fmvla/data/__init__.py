"""Episode store (HDF5), demonstration generation, wrench processing and the Stage-1/Stage-2 datasets."""
