//! Benchmark protocols (to be written).
