//! A CSV upload: parsed and validated as `POST /v1/datasets` does. Any bytes must give a
//! dataset or a named error, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use ursa::service::{DatasetLimits, parse_csv};

fuzz_target!(|data: &[u8]| {
    if let Ok(upload) = parse_csv(data, None) {
        let _ = upload.validate(DatasetLimits { max_values: 100_000 });
    }
});
