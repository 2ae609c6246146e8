//! `io.error_png`: the relative depth error |pred − gt| / gt of each view
//! (`eval.depth`'s `error` output) as a colour-mapped PNG with its key:
//! turbo from 0 (blue) to `max_error` (red, and everything above), black
//! where the GT has no depth, white where the GT has depth but the
//! prediction has none. Small maps are enlarged by whole pixels.

use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};
use mvsflow_core::param::OutputPath;
use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    Params, Port, RunCtx,
};
use plotters::style::IntoFont;

use crate::eval::depth::ErrorMap;
use crate::formats::colormap::{turbo, write_png};
use crate::formats::plot::SANS;

const BLACK: [u8; 3] = [0, 0, 0];
const WHITE: [u8; 3] = [255, 255, 255];
/// Height of one line of the key.
const LINE: u32 = 14;

const ERROR: Port<ErrorMap> = Port::new("error", "Relative error map from eval.depth");

/// Maps narrower than this are enlarged by an integer factor.
const MIN_WIDTH: u32 = 320;
/// The key needs this much width.
const KEY_WIDTH: u32 = 248;

fn error_color(e: f32, max_error: f32) -> [u8; 3] {
    if e.is_nan() {
        BLACK
    } else if e.is_infinite() {
        WHITE
    } else {
        turbo(0.04 + 0.92 * (e / max_error).clamp(0.0, 1.0))
    }
}

fn fill_rect(img: &mut RgbImage, x: u32, y: u32, w: u32, h: u32, color: [u8; 3]) {
    let (iw, ih) = img.dimensions();
    for yy in y..(y + h).min(ih) {
        for xx in x..(x + w).min(iw) {
            img.put_pixel(xx, yy, Rgb(color));
        }
    }
}

/// The figure: the enlarged error map above a colour key.
pub fn render_error_map(error: &ErrorMap, max_error: f32) -> RgbImage {
    let (w, h) = (error.width.max(1), error.height.max(1));
    let k = MIN_WIDTH.div_ceil(w).clamp(1, 64);
    let width = (w * k).max(KEY_WIDTH);
    let key_top = h * k + 4;
    let height = key_top + 3 * LINE + 4;
    let mut img = RgbImage::from_pixel(width, height, Rgb([40, 40, 40]));
    for row in 0..error.height {
        for col in 0..error.width {
            let e = error.data[(row * error.width + col) as usize];
            fill_rect(&mut img, col * k, row * k, k, k, error_color(e, max_error));
        }
    }
    let pct = |x: f32| {
        let s = format!("{:.2}", 100.0 * x);
        format!("{}%", s.trim_end_matches('0').trim_end_matches('.'))
    };
    // Key, line 1: the colour bar from 0 to max_error; its labels leave
    // ~14 px at the left and ~48 px at the right.
    let (x0, x1) = (16, width.saturating_sub(52));
    for x in x0..x1.max(x0 + 1) {
        let t = (x - x0) as f32 / (x1.saturating_sub(x0).max(1)) as f32;
        fill_rect(
            &mut img,
            x,
            key_top + 2,
            1,
            LINE - 4,
            turbo(0.04 + 0.92 * t),
        );
    }
    let y2 = key_top + 2 * LINE;
    fill_rect(&mut img, 4, y2 + 2, LINE - 4, LINE - 4, BLACK);
    fill_rect(&mut img, 88, y2 + 2, LINE - 4, LINE - 4, WHITE);
    let texts = [
        ("0".to_string(), 4, key_top),
        (pct(max_error) + "+", x1 + 4, key_top),
        ("|pred - gt| / gt".to_string(), 4, key_top + LINE),
        ("no GT".to_string(), 4 + LINE, y2),
        ("no prediction".to_string(), 88 + LINE, y2),
    ];
    crate::formats::plot::draw_on(&mut img, |root| {
        let style = (SANS, 12).into_font().color(&plotters::style::WHITE);
        for (text, x, y) in &texts {
            root.draw(&plotters::element::Text::new(
                text.as_str(),
                (*x as i32, *y as i32),
                style.clone(),
            ))?;
        }
        Ok(())
    });
    img
}

mvsflow_core::node_params! {
    /// Parameters of `io.error_png`.
    pub struct ErrorPngParams {
        /// Output directory; files are `{item}.png` (`error.png` for a scene-level run)
        pub dir: OutputPath = "error_png";
        /// Relative error at the red end of the colour scale (larger errors saturate)
        pub max_error: f64 = 0.05, in [1e-9, 1e9];
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "io.error_png",
            NodeKind::Map,
            "Write each view's relative depth error as a colour-mapped PNG with a key (black: no GT, white: no prediction)",
        )
        .input(ERROR.spec())
        .params(ErrorPngParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = ErrorPngParams::from_params(params)?;
        Ok(NodeImpl::Map(Box::new(ErrorPng {
            dir: p.dir.path().to_path_buf(),
            max_error: p.max_error as f32,
        })))
    }
}

struct ErrorPng {
    dir: PathBuf,
    max_error: f32,
}

fn rel_path(dir: &Path, ctx: &RunCtx) -> PathBuf {
    super::item_file(dir, ctx, "error", "png")
}

impl MapNode for ErrorPng {
    fn run(&self, ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let error = inputs.get(ERROR)?;
        if error.data.len() != error.width as usize * error.height as usize {
            return Err(NodeError::msg(format!(
                "error map is {}x{} with {} values",
                error.width,
                error.height,
                error.data.len()
            )));
        }
        let img = render_error_map(error, self.max_error);
        ctx.write_atomic(&rel_path(&self.dir, ctx), |w| write_png(w, &img))?;
        Ok(Outputs::new())
    }

    fn outputs_exist(&self, ctx: &RunCtx) -> bool {
        ctx.output_path(&rel_path(&self.dir, ctx)).exists()
    }
}

#[cfg(test)]
mod tests {
    use image::GenericImageView;

    use super::*;

    #[test]
    fn colours_and_layout() {
        let error = ErrorMap {
            width: 4,
            height: 2,
            data: vec![0.0, 0.025, 0.05, 1.0, f32::NAN, f32::INFINITY, 0.0, 0.0],
        };
        let img = render_error_map(&error, 0.05);
        // 4 px wide -> enlarged 64x (at most) to 256 px.
        assert_eq!(img.width(), 256);
        let at = |col: u32, row: u32| img.get_pixel(col * 64 + 32, row * 64 + 32).0;
        assert_eq!(at(0, 0), turbo(0.04));
        assert_eq!(at(1, 0), turbo(0.5));
        assert_eq!(at(2, 0), turbo(0.96));
        assert_eq!(at(3, 0), turbo(0.96), "saturates above max_error");
        assert_eq!(at(0, 1), BLACK);
        assert_eq!(at(1, 1), WHITE);
        assert!(img.height() > 128 + 3 * LINE, "room for the key");
        // The key's labels are set in white.
        let key = img.view(0, 128 + 4 + LINE, 120, LINE).to_image();
        assert!(
            key.pixels().filter(|p| p.0[0] > 200).count() > 20,
            "key text drawn"
        );
        // A wide map is not enlarged, and the key still fits.
        let wide = ErrorMap {
            width: 400,
            height: 3,
            data: vec![0.01; 1200],
        };
        assert_eq!(render_error_map(&wide, 0.05).width(), 400);
    }
}
