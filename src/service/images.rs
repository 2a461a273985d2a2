//! Image sets: validation of uploaded pictures and their metadata.
//!
//! Every file is decoded on upload (in parallel), so that a corrupt, truncated or oversized
//! picture is refused with its name before anything is stored: an upload is all or nothing.

use image::ImageReader;
use rayon::prelude::*;

use super::UrsaError;
use crate::model::{ImageMetadata, ImageRecord, new_id};
use crate::store::blobs::sha256_hex;

/// One uploaded file.
#[derive(Debug, Clone)]
pub struct UploadedImage {
    pub file_name: String,
    pub bytes: Vec<u8>,
}

/// Limits on each uploaded picture.
#[derive(Debug, Clone, Copy)]
pub struct ImageLimits {
    pub max_bytes: usize,
    pub max_pixels: u64,
}

impl Default for ImageLimits {
    fn default() -> Self {
        ImageLimits {
            max_bytes: 32 << 20,
            max_pixels: 40_000_000,
        }
    }
}

/// A validated picture ready to store: its record (ids assigned, position within the upload)
/// and its bytes.
pub struct CheckedImage {
    pub record: ImageRecord,
    pub bytes: Vec<u8>,
}

/// Parses the `metadata` part: a JSON array aligned with the images.
pub fn parse_metadata(text: &str) -> Result<Vec<ImageMetadata>, UrsaError> {
    super::parse_json(text.as_bytes(), "metadata", "metadata")
}

fn check_one(
    i: usize,
    file: &UploadedImage,
    limits: ImageLimits,
) -> Result<(String, u32, u32), UrsaError> {
    let field = || format!("image[{i}]");
    let name = &file.file_name;
    if file.bytes.is_empty() {
        return Err(UrsaError::invalid(
            field(),
            format!("{name}: the file is empty"),
        ));
    }
    if file.bytes.len() > limits.max_bytes {
        return Err(UrsaError::invalid(
            field(),
            format!(
                "{name}: {} bytes exceed the limit of {}",
                file.bytes.len(),
                limits.max_bytes
            ),
        ));
    }
    let reader = ImageReader::new(std::io::Cursor::new(&file.bytes))
        .with_guessed_format()
        .map_err(|e| UrsaError::invalid(field(), format!("{name}: {e}")))?;
    let format = match reader.format() {
        Some(image::ImageFormat::Png) => "png",
        Some(image::ImageFormat::Jpeg) => "jpeg",
        _ => {
            return Err(UrsaError::invalid(
                field(),
                format!("{name}: not a PNG or JPEG image"),
            ));
        }
    };
    // Dimensions come from the header, so a huge declared size is refused before any pixel
    // buffer is allocated.
    let (w, h) = reader
        .into_dimensions()
        .map_err(|e| UrsaError::invalid(field(), format!("{name}: unreadable header: {e}")))?;
    if u64::from(w) * u64::from(h) > limits.max_pixels {
        return Err(UrsaError::invalid(
            field(),
            format!(
                "{name}: {w} x {h} pixels exceed the limit of {}",
                limits.max_pixels
            ),
        ));
    }
    let mut reader = ImageReader::new(std::io::Cursor::new(&file.bytes))
        .with_guessed_format()
        .expect("read above");
    reader.no_limits();
    reader
        .decode()
        .map_err(|e| UrsaError::invalid(field(), format!("{name}: corrupt or truncated: {e}")))?;
    Ok((format.to_string(), w, h))
}

/// Decodes every file and pairs it with its metadata; the first problem rejects the upload.
pub fn check_images(
    set_id: &str,
    files: Vec<UploadedImage>,
    metadata: Option<Vec<ImageMetadata>>,
    limits: ImageLimits,
) -> Result<Vec<CheckedImage>, UrsaError> {
    if files.is_empty() {
        return Err(UrsaError::invalid(
            "image",
            "the upload holds no part named 'image'",
        ));
    }
    let metadata = match metadata {
        Some(m) if m.len() != files.len() => {
            return Err(UrsaError::invalid(
                "metadata",
                format!("has {} entries for {} images", m.len(), files.len()),
            ));
        }
        Some(m) => m,
        None => vec![ImageMetadata::default(); files.len()],
    };
    let checked: Vec<Result<(String, u32, u32), UrsaError>> = files
        .par_iter()
        .enumerate()
        .map(|(i, f)| check_one(i, f, limits))
        .collect();
    files
        .into_iter()
        .zip(metadata)
        .zip(checked)
        .enumerate()
        .map(|(position, ((file, metadata), check))| {
            let (format, width, height) = check?;
            let record = ImageRecord {
                id: new_id(),
                image_set_id: set_id.to_string(),
                position,
                sha256: sha256_hex(&file.bytes),
                file_name: file.file_name,
                format,
                width,
                height,
                bytes: file.bytes.len(),
                metadata,
            };
            Ok(CheckedImage {
                record,
                bytes: file.bytes,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(w: u32, h: u32) -> Vec<u8> {
        let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    fn upload(name: &str, bytes: Vec<u8>) -> UploadedImage {
        UploadedImage {
            file_name: name.into(),
            bytes,
        }
    }

    fn message(r: Result<Vec<CheckedImage>, UrsaError>) -> String {
        match r {
            Err(e) => e.to_string(),
            Ok(_) => panic!("expected a rejection"),
        }
    }

    #[test]
    fn good_png_is_accepted_with_its_size() {
        let out = check_images(
            "s",
            vec![upload("a.png", png(5, 3))],
            None,
            ImageLimits::default(),
        )
        .unwrap();
        assert_eq!(
            (
                out[0].record.width,
                out[0].record.height,
                out[0].record.format.as_str()
            ),
            (5, 3, "png")
        );
        assert_eq!(out[0].record.sha256.len(), 64);
    }

    #[test]
    fn bad_files_are_named() {
        let limits = ImageLimits::default();
        let mut truncated = png(40, 40);
        truncated.truncate(truncated.len() / 2);
        for (file, expected) in [
            (upload("empty.png", vec![]), "empty.png: the file is empty"),
            (
                upload("junk.bin", b"not an image at all".to_vec()),
                "junk.bin: not a PNG or JPEG",
            ),
            (
                upload("half.png", truncated),
                "half.png: corrupt or truncated",
            ),
        ] {
            let msg = message(check_images(
                "s",
                vec![upload("ok.png", png(2, 2)), file],
                None,
                limits,
            ));
            assert!(
                msg.starts_with("image[1]: ") && msg.contains(expected),
                "{msg}"
            );
        }
    }

    #[test]
    fn huge_declared_size_is_refused_from_the_header() {
        let bytes = crate::datagen::png_declaring_size(50_000, 50_000);
        let msg = message(check_images(
            "s",
            vec![upload("big.png", bytes)],
            None,
            ImageLimits::default(),
        ));
        assert!(msg.contains("50000 x 50000 pixels exceed"), "{msg}");
    }

    #[test]
    fn metadata_must_align() {
        let meta = parse_metadata(
            r#"[{"object_id": "a", "view": {"theta_deg": 10, "phi_deg": 20}}, {"label": "x"}]"#,
        )
        .unwrap();
        let msg = message(check_images(
            "s",
            vec![upload("a.png", png(2, 2))],
            Some(meta),
            ImageLimits::default(),
        ));
        assert!(
            msg.starts_with("metadata: has 2 entries for 1 images"),
            "{msg}"
        );
        let e = parse_metadata(r#"[{"colour": 1}]"#)
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("metadata[0].colour") || e.starts_with("metadata[0]"),
            "{e}"
        );
    }
}
