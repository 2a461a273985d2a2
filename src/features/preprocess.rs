//! Picture bytes to network input, as a model's [`InputSpec`] says: decode (the `image` crate),
//! centre square crop of `crop_fraction` of the shorter side, resize (`fast_image_resize`,
//! SIMD) to the input size, reorder channels, `(x - mean) / std`, write NCHW or NHWC.
//!
//! The crop box is rounded to whole pixels the way PIL-based Python pipelines do
//! (`side = int(min(w, h) * fraction)`, `left = (w - side) // 2`), so that features computed
//! here and by a Python reference from the same file agree closely.

use fast_image_resize::images::Image;
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};

use super::config::{ChannelOrder, Filter, InputSpec, Layout};

/// The centred square crop `(left, top, side)` of a `width x height` picture.
pub fn centre_crop(width: u32, height: u32, fraction: f32) -> (u32, u32, u32) {
    let shorter = width.min(height);
    let side = ((shorter as f64 * fraction as f64) as u32).clamp(1, shorter.max(1));
    ((width - side) / 2, (height - side) / 2, side)
}

fn algorithm(filter: Filter) -> ResizeAlg {
    match filter {
        Filter::Nearest => ResizeAlg::Nearest,
        Filter::Bilinear => ResizeAlg::Convolution(FilterType::Bilinear),
        Filter::CatmullRom => ResizeAlg::Convolution(FilterType::CatmullRom),
        Filter::Lanczos3 => ResizeAlg::Convolution(FilterType::Lanczos3),
    }
}

/// Decodes `bytes` and writes the network input for it into `out` (length `3 * width *
/// height` of the spec). Errors are messages for a user: the file is named by the caller.
pub fn preprocess_into(bytes: &[u8], spec: &InputSpec, out: &mut [f32]) -> Result<(), String> {
    let (w, h) = (spec.width, spec.height);
    assert_eq!(out.len(), 3 * w as usize * h as usize, "output buffer size");
    let decoded = image::load_from_memory(bytes).map_err(|e| format!("cannot decode: {e}"))?;
    let rgb = decoded.to_rgb8();
    let (iw, ih) = rgb.dimensions();
    if iw == 0 || ih == 0 {
        return Err("image has no pixels".into());
    }
    let src = Image::from_vec_u8(iw, ih, rgb.into_raw(), PixelType::U8x3)
        .map_err(|e| format!("cannot resize: {e}"))?;
    let (left, top, side) = centre_crop(iw, ih, spec.resize.crop_fraction);
    let mut dst = Image::new(w, h, PixelType::U8x3);
    let options = ResizeOptions::new()
        .resize_alg(algorithm(spec.resize.filter))
        .crop(left as f64, top as f64, side as f64, side as f64);
    Resizer::new()
        .resize(&src, &mut dst, &options)
        .map_err(|e| format!("cannot resize: {e}"))?;
    write_normalised(dst.buffer(), spec, out);
    Ok(())
}

/// Interleaved RGB bytes to the normalised tensor layout of the spec.
fn write_normalised(rgb: &[u8], spec: &InputSpec, out: &mut [f32]) {
    let plane = spec.width as usize * spec.height as usize;
    // Source channel feeding each output channel.
    let source = match spec.channel_order {
        ChannelOrder::Rgb => [0, 1, 2],
        ChannelOrder::Bgr => [2, 1, 0],
    };
    let scale: [f32; 3] = std::array::from_fn(|c| 1.0 / spec.std[c]);
    for (p, px) in rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            let v = (px[source[c]] as f32 - spec.mean[c]) * scale[c];
            match spec.layout {
                Layout::Nchw => out[c * plane + p] = v,
                Layout::Nhwc => out[p * 3 + c] = v,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::config::ResizeSpec;

    fn spec(layout: Layout, order: ChannelOrder, crop: f32) -> InputSpec {
        InputSpec {
            name: "input".into(),
            layout,
            width: 4,
            height: 4,
            channel_order: order,
            mean: [127.0, 127.0, 127.0],
            std: [128.0, 128.0, 128.0],
            resize: ResizeSpec {
                crop_fraction: crop,
                filter: Filter::CatmullRom,
            },
        }
    }

    fn png(width: u32, height: u32, f: impl Fn(u32, u32) -> [u8; 3]) -> Vec<u8> {
        let img = image::RgbImage::from_fn(width, height, |x, y| image::Rgb(f(x, y)));
        let mut bytes = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .unwrap();
        bytes
    }

    #[test]
    fn crop_is_centred_and_rounded_like_pil() {
        assert_eq!(centre_crop(640, 480, 0.875), (110, 30, 420));
        assert_eq!(centre_crop(128, 128, 1.0), (0, 0, 128));
        assert_eq!(centre_crop(1, 9, 0.5), (0, 4, 1));
    }

    #[test]
    fn solid_colour_is_normalised_in_each_layout_and_order() {
        let bytes = png(10, 6, |_, _| [255, 127, 63]);
        let mut out = vec![0.0; 48];
        preprocess_into(
            &bytes,
            &spec(Layout::Nchw, ChannelOrder::Rgb, 1.0),
            &mut out,
        )
        .unwrap();
        let expect = [1.0, 0.0, -0.5];
        for c in 0..3 {
            for v in &out[c * 16..(c + 1) * 16] {
                assert!((v - expect[c]).abs() < 1e-6, "{c}: {v}");
            }
        }
        preprocess_into(
            &bytes,
            &spec(Layout::Nhwc, ChannelOrder::Bgr, 0.5),
            &mut out,
        )
        .unwrap();
        for px in out.chunks(3) {
            assert!((px[0] + 0.5).abs() < 1e-6 && px[1].abs() < 1e-6 && (px[2] - 1.0).abs() < 1e-6);
        }
    }

    #[test]
    fn the_crop_keeps_the_centre() {
        // Left half black, right half white, 8x4: the centred 4x4 crop straddles the edge, so
        // its left output columns are dark and its right ones bright.
        let bytes = png(8, 4, |x, _| if x < 4 { [0; 3] } else { [255; 3] });
        let mut out = vec![0.0; 48];
        preprocess_into(
            &bytes,
            &spec(Layout::Nchw, ChannelOrder::Rgb, 1.0),
            &mut out,
        )
        .unwrap();
        assert!(out[0] < -0.9 && out[3] > 0.9, "{:?}", &out[..4]);
    }

    #[test]
    fn garbage_is_an_error_not_a_panic() {
        let mut out = vec![0.0; 48];
        let spec = spec(Layout::Nchw, ChannelOrder::Rgb, 1.0);
        assert!(preprocess_into(b"not an image", &spec, &mut out).is_err());
        assert!(preprocess_into(&[], &spec, &mut out).is_err());
    }
}
