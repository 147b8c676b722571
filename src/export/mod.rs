//! Exporters: texture maps, glTF 2.0, OBJ/MTL with PBR keys, fitted graph files.
