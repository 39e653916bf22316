"""MuJoCo models below every stage: model files (resolving, compiling), geom meshes, a body's surfaces."""
