//! Training (paper Sec. 3.4 and implementation details): the losses, the ground-truth
//! normalisation and augmentation of synthetic training clips, Adam with parameter groups and a
//! warm-up + cosine schedule, the two phases, resumable checkpoints, periodic held-out
//! evaluation and a PNG plot of the loss curves. `dept3r train` is the front end.

pub mod data;
mod fused_loss;
pub mod losses;
pub mod optim;
pub mod phase;
pub mod plot;
pub mod prefetch;
pub mod trainer;

pub use data::{sample, Sample, SampleConfig};
pub use optim::{Adam, ParamGroup, Schedule};
pub use phase::{Phase, Phases};
pub use prefetch::StepTimes;
pub use trainer::{
    batch_forward, batch_loss, differences, predictions_loss, stored_run, Batch, EvalRecord,
    History, LossRecord, LossWeights, NoProgress, Progress, RunEnd, Start, TrainOptions, Trainable,
    Trainer,
};
