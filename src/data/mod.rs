//! Dataset readers, the benchmark builder (`matr prepare`) and the training / evaluation loader.
