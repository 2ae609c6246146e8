//! An mvsflow plugin with two depth-map nodes: `depthfilter.median`, an
//! edge-aware median filter that removes speckle and smooths within
//! surfaces without blurring across depth edges, and `depthfilter.speckle`,
//! which corrupts a depth map with outliers (for robustness ablations).
//! It depends on nothing but `mvsflow-plugin-api`.

use mvsflow_plugin_api::{Inputs, Node, Outputs, Param, Params, Plugin, Tensor};

mod filter;

fn median(inputs: &Inputs, params: &Params) -> Result<Outputs, String> {
    let depth = inputs.tensor("depth")?;
    let &[height, width] = depth.shape() else {
        return Err(format!(
            "expected an H×W depth map, got shape {:?}",
            depth.shape()
        ));
    };
    let settings = filter::Median {
        radius: params.int("radius")? as usize,
        edge: params.float("edge")? as f32,
        min_support: params.float("min_support")? as f32,
        fill_holes: params.bool("fill_holes")?,
    };
    let data = match depth.as_f32() {
        Some(d) => settings.apply(d, width, height),
        None => settings.apply(&depth.to_f32_vec()?, width, height),
    };
    Ok(Outputs::new().with("depth", Tensor::f32(&[height, width], data)?))
}

fn speckle(inputs: &Inputs, params: &Params) -> Result<Outputs, String> {
    let depth = inputs.tensor("depth")?;
    let mut data = depth.to_f32_vec()?;
    filter::speckle(
        &mut data,
        params.float("fraction")? as f32,
        params.float("amplitude")? as f32,
        params.int("seed")? as u64,
    );
    Ok(Outputs::new().with("depth", Tensor::f32(depth.shape(), data)?))
}

fn plugin() -> Plugin {
    Plugin::new(
        "depthfilter",
        env!("CARGO_PKG_VERSION"),
        "Depth-map filters (example plugin)",
    )
    .node(
        Node::new(
            "median",
            "Edge-aware median filter of a depth map: removes speckle, keeps depth edges",
            median,
        )
        .input("depth", "DepthMap", "Depth to filter")
        .output_like("depth", "DepthMap", "Filtered depth", "depth")
        .param(Param::int("radius", 1, "Window radius r: (2r+1)² pixels").range(1.0, 7.0))
        .param(
            Param::float(
                "edge",
                0.03,
                "Relative depth difference beyond which a neighbour lies across an edge",
            )
            .range(0.0, 1.0),
        )
        .param(
            Param::float(
                "min_support",
                0.2,
                "Share of the window on the pixel's surface below which it is an outlier",
            )
            .range(0.0, 1.0),
        )
        .param(Param::bool(
            "fill_holes",
            false,
            "Give pixels without depth the median of their window",
        )),
    )
    .node(
        Node::new(
            "speckle",
            "Corrupt a depth map with outliers (robustness ablations, filter tests)",
            speckle,
        )
        .input("depth", "DepthMap", "Clean depth")
        .output_like("depth", "DepthMap", "Depth with outliers", "depth")
        .param(Param::float("fraction", 0.05, "Share of pixels replaced").range(0.0, 1.0))
        .param(
            Param::float(
                "amplitude",
                0.5,
                "Outliers are depth·(1 ± u·amplitude), u uniform in [0.5, 1]",
            )
            .range(0.0, 0.99),
        )
        .param(Param::int(
            "seed",
            0,
            "Seed of the outlier positions and values",
        )),
    )
}

mvsflow_plugin_api::export_plugin!(plugin);
