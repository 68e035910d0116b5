//! Datasets and evaluation: the paper's tables (3D tracking and reconstruction, APD/EPE with
//! global median scaling) for any [`Predictor`], on synthetic sequences or on TAPVid-3D,
//! TUM RGB-D and PointOdyssey files.

pub mod data;
pub mod model_predictor;
pub mod npz;
pub mod odometry;
pub mod pointodyssey;
pub mod predictor;
pub mod protocol;
pub mod spec;
pub mod synth;
pub mod tapvid3d;
pub mod tum;

pub use data::{DensePoints, EvalSequence, GtTracks};
pub use predictor::{OraclePredictor, Predictor, SequenceInput, SequencePrediction};
pub use protocol::{evaluate_sequence, evaluate_sequence_with, EvalReport, Row, SequenceReport};
pub use spec::{DataSpec, LoadOptions};
