//! Datasets and evaluation.
