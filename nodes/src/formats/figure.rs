//! Drawing for the PNG figures (`io.error_png`, `io.metrics_png`): filled
//! rectangles and text in an 8x8 bitmap font (font8x8, public-domain
//! glyphs) on an RGB image — enough for labelled bar plots and colour keys
//! without a plotting library or a system font.

use font8x8::legacy::BASIC_LEGACY;
use image::{Rgb, RgbImage};

pub const WHITE: [u8; 3] = [255, 255, 255];
pub const BLACK: [u8; 3] = [0, 0, 0];
pub const GREY: [u8; 3] = [120, 120, 120];

/// Side of one glyph cell at scale 1, in pixels.
pub const GLYPH: u32 = 8;

pub fn fill_rect(img: &mut RgbImage, x: u32, y: u32, w: u32, h: u32, color: [u8; 3]) {
    let (iw, ih) = img.dimensions();
    for yy in y..(y + h).min(ih) {
        for xx in x..(x + w).min(iw) {
            img.put_pixel(xx, yy, Rgb(color));
        }
    }
}

/// Draw `text` with its top-left corner at (x, y), each font pixel a
/// `scale` x `scale` square; characters outside ASCII print as `?`.
/// Returns the x after the last glyph.
pub fn draw_text(
    img: &mut RgbImage,
    x: u32,
    y: u32,
    text: &str,
    scale: u32,
    color: [u8; 3],
) -> u32 {
    let mut cx = x;
    for ch in text.chars() {
        let code = if ch.is_ascii() {
            ch as usize
        } else {
            '?' as usize
        };
        let glyph = BASIC_LEGACY[code];
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8u32 {
                // font8x8: bit 0 is the leftmost pixel.
                if bits >> col & 1 == 1 {
                    fill_rect(
                        img,
                        cx + col * scale,
                        y + row as u32 * scale,
                        scale,
                        scale,
                        color,
                    );
                }
            }
        }
        cx += GLYPH * scale;
    }
    cx
}

/// Width of `text` in pixels at `scale`.
pub fn text_width(text: &str, scale: u32) -> u32 {
    text.chars().count() as u32 * GLYPH * scale
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_draws_inside_its_cells() {
        let mut img = RgbImage::from_pixel(40, 10, Rgb(WHITE));
        let end = draw_text(&mut img, 1, 1, "Hi%", 1, BLACK);
        assert_eq!(end, 1 + 3 * 8);
        assert_eq!(text_width("Hi%", 2), 48);
        let dark = |x0: u32, x1: u32| {
            (x0..x1)
                .flat_map(|x| (0..10).map(move |y| (x, y)))
                .filter(|&(x, y)| img.get_pixel(x, y).0 == BLACK)
                .count()
        };
        assert!(dark(1, 9) > 10, "H has ink");
        assert_eq!(dark(25, 40), 0, "nothing past the text");
        // 'H' is symmetric: its two vertical strokes are the same.
        let left: Vec<_> = (0..10).map(|y| img.get_pixel(1, y).0).collect();
        let right: Vec<_> = (0..10).map(|y| img.get_pixel(6, y).0).collect();
        assert_eq!(left, right);
        fill_rect(&mut img, 38, 8, 10, 10, GREY);
        assert_eq!(img.get_pixel(39, 9).0, GREY);
    }
}
