//! The whole CER-MVS network as one module tree (docs/reproduction.md): the
//! feature encoder, the context encoder and the update operator, with field
//! paths equal to the published checkpoint keys after stripping `module.`.

use burn::module::Module;
use burn::tensor::Device;

use crate::net::encoder::{BasicEncoder, CONTEXT_DIM, FEATURE_DIM};
use crate::net::update::UpdateBlock;

#[derive(Module, Debug)]
pub struct CerMvs {
    /// Feature encoder (instance norm), 64 channels at 1/4 resolution.
    pub fnet: BasicEncoder,
    /// Context encoder (no norm), 128 channels, reference view only.
    pub cnet: BasicEncoder,
    pub update_block: UpdateBlock,
}

impl CerMvs {
    /// `aggregations`: neighbour aggregations stacked by the lookup (1 for
    /// the published checkpoints, which average over neighbours).
    pub fn new(device: &Device, aggregations: usize) -> Self {
        CerMvs {
            fnet: BasicEncoder::new(device, FEATURE_DIM),
            cnet: BasicEncoder::new(device, CONTEXT_DIM),
            update_block: UpdateBlock::new(device, aggregations),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parameter_tree_matches_the_checkpoint() {
        let model = CerMvs::new(&Device::flex(), 1);
        // 62 tensors, 1,114,498 parameters (parity README, weights.safetensors).
        assert_eq!(model.num_params(), 1_114_498);
    }
}
