//! Image sets: validation of uploaded pictures and their metadata, and pages of a set's
//! pictures.
//!
//! Every file is decoded on upload (in parallel), so that a corrupt, truncated or oversized
//! picture is refused with its name before anything is stored: an upload is all or nothing.

use image::ImageReader;
use rayon::prelude::*;

pub mod picture_names;

pub use picture_names::{NameRule, UploadMetadata};

use super::UrsaError;
use crate::model::{ImageMetadata, ImageRecord, View, new_id};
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
    /// All files of one upload together (a gRPC stream of many messages included).
    pub max_upload_bytes: usize,
    /// Largest decoded pixel buffer of one picture (pictures are decoded in parallel, one
    /// per core): a 6,000 x 6,000 16-bit RGB PNG decodes to 216 MB.
    pub max_decoded_bytes: u64,
}

impl Default for ImageLimits {
    fn default() -> Self {
        ImageLimits {
            max_bytes: 32 << 20,
            max_pixels: 40_000_000,
            max_upload_bytes: 64 << 20,
            max_decoded_bytes: 256 << 20,
        }
    }
}

impl ImageLimits {
    /// Refuses an upload once its files add up to more than `max_upload_bytes`; a
    /// streaming transport calls it as the bytes arrive, before it buffers more.
    pub fn check_upload_total(&self, total: usize) -> Result<(), UrsaError> {
        if total > self.max_upload_bytes {
            return Err(UrsaError::TooLarge {
                limit: self.max_upload_bytes,
            });
        }
        Ok(())
    }
}

/// Longest text of a metadata field (`object_id`, `scene`, ...) and of a file name.
pub const MAX_TEXT_CHARS: usize = 1000;

/// Checks a picture's metadata: texts of at most [`MAX_TEXT_CHARS`], view angles finite and
/// in range (azimuths in [-360, 360], elevation in [-90, 90]); errors name
/// `metadata[i].field`. HTTP and gRPC uploads both go through it, so nothing stored can
/// fail to read back.
pub fn check_metadata(i: usize, m: &ImageMetadata) -> Result<(), UrsaError> {
    let field = |name: &str| format!("metadata[{i}].{name}");
    for (name, text) in [
        ("object_id", &m.object_id),
        ("scene", &m.scene),
        ("condition", &m.condition),
        ("label", &m.label),
        ("camera", &m.camera),
        ("kind", &m.kind),
    ] {
        if text
            .as_ref()
            .is_some_and(|t| t.chars().count() > MAX_TEXT_CHARS)
        {
            return Err(UrsaError::invalid(
                field(name),
                format!("must be at most {MAX_TEXT_CHARS} characters"),
            ));
        }
    }
    if let Some(View::Angles {
        theta_deg,
        phi_deg,
        object_azimuth_deg,
    }) = &m.view
    {
        let angles = [
            ("view.theta_deg", Some(*theta_deg), 360.0),
            ("view.phi_deg", Some(*phi_deg), 90.0),
            ("view.object_azimuth_deg", *object_azimuth_deg, 360.0),
        ];
        for (name, value, bound) in angles {
            if let Some(v) = value
                && !(v.is_finite() && v.abs() <= bound)
            {
                return Err(UrsaError::invalid(
                    field(name),
                    format!("must be a finite angle in [-{bound}, {bound}] degrees, got {v}"),
                ));
            }
        }
    }
    Ok(())
}

/// One page of a set's pictures (a contact sheet), read from the store as a range: a
/// 7,200-picture set's first page reads 60 records, not 7,200.
#[derive(Debug, Clone)]
pub struct ImageSheet {
    pub meta: crate::model::ImageSetMeta,
    /// The page's pictures, in position order.
    pub images: Vec<ImageRecord>,
    /// Distinct object ids over the whole set.
    pub n_objects: u64,
    /// The page shown (1-based, clamped to the pages there are) and the number of pages.
    pub page: usize,
    pub pages: usize,
}

impl super::Ursa {
    /// Page `page` (1-based; past the end: the last) of `per_page` pictures of set `id`.
    pub async fn image_sheet(
        &self,
        id: &str,
        page: usize,
        per_page: usize,
    ) -> Result<ImageSheet, UrsaError> {
        let meta = self.get_image_set_meta(id).await?;
        let per_page = per_page.max(1);
        let pages = meta.n_images.div_ceil(per_page).max(1);
        let page = page.clamp(1, pages);
        let images = self
            .store
            .list_images_range(id, (page - 1) * per_page, per_page)
            .await?;
        let n_objects = self.store.count_objects(id).await?;
        Ok(ImageSheet {
            meta,
            images,
            n_objects,
            page,
            pages,
        })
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
    if format == "jpeg"
        && let Err(why) = jpeg_structure(&file.bytes)
    {
        return Err(UrsaError::invalid(
            field(),
            format!("{name}: corrupt or truncated JPEG: {why}"),
        ));
    }
    let mut reader = ImageReader::new(std::io::Cursor::new(&file.bytes))
        .with_guessed_format()
        .map_err(|e| UrsaError::invalid(field(), format!("{name}: {e}")))?;
    let mut decode_limits = image::Limits::default();
    decode_limits.max_alloc = Some(limits.max_decoded_bytes);
    decode_limits.max_image_width = Some(w);
    decode_limits.max_image_height = Some(h);
    reader.limits(decode_limits);
    reader.decode().map_err(|e| match e {
        image::ImageError::Limits(_) => UrsaError::invalid(
            field(),
            format!(
                "{name}: decoding {w} x {h} pixels needs more than the limit of {} bytes",
                limits.max_decoded_bytes
            ),
        ),
        other => UrsaError::invalid(field(), format!("{name}: corrupt or truncated: {other}")),
    })?;
    Ok((format.to_string(), w, h))
}

/// Walks a JPEG's marker structure from SOI to EOI: headers by their lengths, entropy-coded
/// scans up to the next marker. The decoder fills a truncated scan with grey and reports no
/// error, so a file cut anywhere after its headers decodes "fine"; a complete file ends its
/// last scan with EOI. (Bytes after EOI, which some cameras append, are allowed.)
pub fn jpeg_structure(b: &[u8]) -> Result<(), String> {
    if b.len() < 4 || b[0] != 0xFF || b[1] != 0xD8 {
        return Err("no start-of-image marker".into());
    }
    let mut i = 2;
    loop {
        // Fill bytes (0xFF) may precede a marker.
        while i < b.len() && b[i] == 0xFF && i + 1 < b.len() && b[i + 1] == 0xFF {
            i += 1;
        }
        if i + 1 >= b.len() {
            return Err("the file ends before its end-of-image marker".into());
        }
        if b[i] != 0xFF {
            return Err(format!("expected a marker at byte {i}"));
        }
        let marker = b[i + 1];
        i += 2;
        match marker {
            0xD9 => return Ok(()),
            0x01 | 0xD0..=0xD7 => continue,
            _ => {}
        }
        if i + 2 > b.len() {
            return Err("the file ends inside a segment header".into());
        }
        let len = usize::from(b[i]) << 8 | usize::from(b[i + 1]);
        if len < 2 || i + len > b.len() {
            return Err(format!(
                "segment {marker:#04x} at byte {} runs past the end",
                i - 2
            ));
        }
        i += len;
        if marker == 0xDA {
            // Entropy-coded data: up to the next marker that is not a stuffed zero or a
            // restart marker.
            loop {
                match b.get(i..i + 2) {
                    None => return Err("the file ends inside a scan".into()),
                    Some([0xFF, 0x00]) | Some([0xFF, 0xD0..=0xD7]) => i += 2,
                    Some([0xFF, 0xFF]) => i += 1,
                    Some([0xFF, _]) => break,
                    Some(_) => i += 1,
                }
            }
        }
    }
}

fn check_upload_total_of(files: &[UploadedImage], limits: ImageLimits) -> Result<(), UrsaError> {
    limits.check_upload_total(files.iter().map(|f| f.bytes.len()).sum())?;
    if let Some(i) = files
        .iter()
        .position(|f| f.file_name.chars().count() > MAX_TEXT_CHARS)
    {
        return Err(UrsaError::invalid(
            format!("image[{i}]"),
            format!("the file name must be at most {MAX_TEXT_CHARS} characters"),
        ));
    }
    Ok(())
}

/// Decodes every file and pairs it with its metadata; the first problem rejects the upload.
pub fn check_images(
    set_id: &str,
    files: Vec<UploadedImage>,
    metadata: UploadMetadata,
    limits: ImageLimits,
) -> Result<Vec<CheckedImage>, UrsaError> {
    if files.is_empty() {
        return Err(UrsaError::invalid(
            "image",
            "the upload holds no part named 'image'",
        ));
    }
    let metadata = match metadata.resolve(&files)? {
        Some(m) if m.len() != files.len() => {
            return Err(UrsaError::invalid(
                "metadata",
                format!("has {} entries for {} images", m.len(), files.len()),
            ));
        }
        Some(m) => m,
        None => vec![ImageMetadata::default(); files.len()],
    };
    for (i, m) in metadata.iter().enumerate() {
        check_metadata(i, m)?;
    }
    check_upload_total_of(&files, limits)?;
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
            UploadMetadata::default(),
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
                UploadMetadata::default(),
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
            UploadMetadata::default(),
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
            Some(meta).into(),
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
