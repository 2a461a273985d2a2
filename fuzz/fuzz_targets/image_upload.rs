//! An image upload: the file bytes (PNG, JPEG or anything) and a metadata part, checked and
//! decoded as `POST /v1/image-sets` does, under small limits. The first two bytes give the
//! length of the metadata text that follows; the rest is the file.
#![no_main]

use libfuzzer_sys::fuzz_target;
use ursa::service::images::{ImageLimits, check_images, jpeg_structure};
use ursa::service::{UploadedImage, parse_metadata};

fuzz_target!(|data: &[u8]| {
    if data.len() < 2 {
        return;
    }
    let n = usize::from(u16::from_le_bytes([data[0], data[1]])).min(data.len() - 2);
    let (meta, file) = data[2..].split_at(n);
    let metadata = std::str::from_utf8(meta)
        .ok()
        .filter(|t| !t.is_empty())
        .and_then(|t| parse_metadata(t).ok());
    let _ = jpeg_structure(file);
    let limits = ImageLimits {
        max_bytes: 1 << 20,
        max_pixels: 1 << 20,
        max_upload_bytes: 1 << 21,
        max_decoded_bytes: 16 << 20,
    };
    let files = vec![UploadedImage {
        file_name: "fuzz".into(),
        bytes: file.to_vec(),
    }];
    let _ = check_images("set", files, metadata, limits);
});
