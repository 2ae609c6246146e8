//! Training: the CER-MVS loss ("dynamic supervision" and the paper's
//! variants), the `train.loss` node, the trainable parameter store, the
//! trainer behind `mvsflow train` (AdamW, clipping, checkpoints) and the
//! loss curve.

pub mod augment;
pub mod curve;
pub mod loss;
pub mod loss_node;
pub mod params;
pub mod trainer;
