//! Training: the CER-MVS loss ("dynamic supervision" and the paper's
//! variants). The trainer and the training graph nodes build on it.

pub mod loss;
