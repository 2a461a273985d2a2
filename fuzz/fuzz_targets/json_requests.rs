//! JSON bodies of the endpoints that take them, through the core's parsing and checks: a
//! dataset upload, a clustering request (resolved against a dataset size, its cost
//! estimated), and every job kind's parameters. The first byte picks the request kind.
#![no_main]

use libfuzzer_sys::fuzz_target;
use ursa::service::jobs::{JOB_KINDS, JobSpec};
use ursa::service::{ClusterRequest, DatasetLimits, NewDataset, parse_json};

fuzz_target!(|data: &[u8]| {
    let Some((&which, body)) = data.split_first() else {
        return;
    };
    match which % 3 {
        0 => {
            if let Ok(upload) = parse_json::<NewDataset>(body, "body", "") {
                let _ = upload.validate(DatasetLimits { max_values: 100_000 });
            }
        }
        1 => {
            if let Ok(r) = parse_json::<ClusterRequest>(body, "body", "") {
                let n = usize::from(body.first().copied().unwrap_or(1)) * 1000 + 1;
                if let Ok((algorithm, _)) = r.resolve(n) {
                    let cost = algorithm.cost(n, 64);
                    assert!(cost.bytes >= 0.0 && !cost.bytes.is_nan());
                }
            }
        }
        _ => {
            let kind = JOB_KINDS[usize::from(body.first().copied().unwrap_or(0)) % JOB_KINDS.len()];
            if let Ok(params) = serde_json::from_slice::<serde_json::Value>(body.get(1..).unwrap_or(&[])) {
                let _ = JobSpec::parse(kind, &params);
            }
        }
    }
});
