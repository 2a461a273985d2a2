//! Thumbnails of stored pictures for contact sheets and sorting pages: the picture scaled to
//! fit a square of `size` pixels (aspect kept, never enlarged) and encoded as JPEG. Pure:
//! bytes in, bytes out.

use std::io::Cursor;

use image::codecs::jpeg::JpegEncoder;

/// The sides a thumbnail may be asked for, and the default.
pub const MIN_SIZE: u32 = 16;
pub const MAX_SIZE: u32 = 1024;
pub const DEFAULT_SIZE: u32 = 256;
/// JPEG quality of thumbnails: small files, no visible blocks at contact-sheet sizes.
const QUALITY: u8 = 85;

/// The JPEG thumbnail of the picture `bytes` (PNG or JPEG), fitting `size x size`.
pub fn thumbnail_jpeg(bytes: &[u8], size: u32) -> Result<Vec<u8>, image::ImageError> {
    let picture = image::load_from_memory(bytes)?;
    let small = if picture.width() <= size && picture.height() <= size {
        picture
    } else {
        // `thumbnail` averages the source area of each target pixel (a box filter): no
        // aliasing when shrinking a lot, and cheaper than a windowed resampling filter.
        picture.thumbnail(size, size)
    };
    let mut out = Cursor::new(Vec::new());
    JpegEncoder::new_with_quality(&mut out, QUALITY).encode_image(&small.to_rgb8())?;
    Ok(out.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(width: u32, height: u32) -> Vec<u8> {
        let img = image::RgbImage::from_fn(width, height, |x, y| {
            image::Rgb([(x % 256) as u8, (y % 256) as u8, 128])
        });
        let mut out = Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    #[test]
    fn thumbnails_fit_the_square_keep_the_aspect_and_never_grow() {
        let t = thumbnail_jpeg(&png(640, 480), 64).unwrap();
        let back = image::load_from_memory(&t).unwrap();
        assert_eq!((back.width(), back.height()), (64, 48));
        assert_eq!(image::guess_format(&t).unwrap(), image::ImageFormat::Jpeg);
        let small = thumbnail_jpeg(&png(40, 30), 64).unwrap();
        let back = image::load_from_memory(&small).unwrap();
        assert_eq!((back.width(), back.height()), (40, 30));
        assert!(thumbnail_jpeg(b"not a picture", 64).is_err());
    }
}
