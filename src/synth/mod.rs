//! Procedural indoor RGB-D scenes rendered into the 7-Scenes layout (`matr synth`).
