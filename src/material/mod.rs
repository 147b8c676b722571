//! Procedural material graphs: ops with forward and adjoint, graph files, the embedded library.
