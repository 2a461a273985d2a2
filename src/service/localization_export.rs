//! The export of a stereo localisation dataset: one tar archive, streamed, holding
//! `labels.jsonl` (a line per sample, [`SampleLabel`]), `dataset.json` (the job's request and
//! result) and every picture under `pictures/`.

use futures::Stream;

use super::localization::SampleLabel;
use super::{Ursa, UrsaError};
use crate::model::ImageRecord;

/// One archive member: a ustar header, the data, padding to 512 bytes.
fn member(path: &str, data: &[u8]) -> Result<Vec<u8>, UrsaError> {
    let mut header = tar::Header::new_ustar();
    header
        .set_path(path)
        .map_err(|e| UrsaError::Internal(format!("archive path {path}: {e}")))?;
    header.set_size(data.len() as u64);
    header.set_mode(0o644);
    header.set_mtime(0);
    header.set_cksum();
    let mut out = Vec::with_capacity(512 + data.len() + 512);
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out.resize(out.len().div_ceil(512) * 512, 0);
    Ok(out)
}

impl Ursa {
    /// A localisation dataset's job (its progress, then its result).
    pub async fn get_localization_dataset(&self, id: &str) -> Result<crate::model::Job, UrsaError> {
        let job = self.get_job(id).await?;
        if job.kind != crate::model::JobKind::LocalizationDataset {
            return Err(UrsaError::not_found("localization dataset", id));
        }
        Ok(job)
    }

    /// The dataset's archive as a stream of byte chunks (a picture each), read from the blob
    /// store as the client takes them: memory stays one picture whatever the dataset's size.
    pub async fn export_localization_dataset(
        &self,
        id: &str,
    ) -> Result<impl Stream<Item = Result<Vec<u8>, UrsaError>> + Send + 'static, UrsaError> {
        let (result, labels) = self.localization_labels(id).await?;
        let job = self.get_job(id).await?;
        let pictures = self.get_image_set(&result.image_set_id).await?.images;
        let lines = labels
            .iter()
            .map(serde_json::to_string)
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| UrsaError::Internal(format!("labels: {e}")))?;
        let mut jsonl = lines.join("\n");
        jsonl.push('\n');
        let about = serde_json::json!({"id": id, "request": job.params, "result": job.result});
        let head = [
            member("labels.jsonl", jsonl.as_bytes())?,
            member("dataset.json", about.to_string().as_bytes())?,
        ]
        .concat();
        let ursa = self.clone();
        let state = (Some(head), pictures.into_iter(), false);
        Ok(futures::stream::unfold(
            state,
            move |(head, mut rest, ended)| {
                let ursa = ursa.clone();
                async move {
                    if let Some(h) = head {
                        return Some((Ok(h), (None, rest, false)));
                    }
                    if ended {
                        return None;
                    }
                    match rest.next() {
                        Some(record) => {
                            let chunk = picture_member(&ursa, &record).await;
                            let stop = chunk.is_err();
                            Some((chunk, (None, rest, stop)))
                        }
                        // Two zero blocks end the archive.
                        None => Some((Ok(vec![0; 1024]), (None, rest, true))),
                    }
                }
            },
        ))
    }
}

async fn picture_member(ursa: &Ursa, record: &ImageRecord) -> Result<Vec<u8>, UrsaError> {
    let bytes = ursa.picture_bytes(record).await?;
    member(&format!("pictures/{}", record.file_name), &bytes)
}

/// Reads an exported archive's labels back (tests and clients in Rust).
pub fn labels_of_archive(archive: &[u8]) -> Result<Vec<SampleLabel>, String> {
    let mut a = tar::Archive::new(archive);
    for entry in a.entries().map_err(|e| e.to_string())? {
        let mut entry = entry.map_err(|e| e.to_string())?;
        if entry.path().map_err(|e| e.to_string())?.to_string_lossy() == "labels.jsonl" {
            let mut text = String::new();
            std::io::Read::read_to_string(&mut entry, &mut text).map_err(|e| e.to_string())?;
            return text
                .lines()
                .map(|l| serde_json::from_str(l).map_err(|e| e.to_string()))
                .collect();
        }
    }
    Err("no labels.jsonl in the archive".into())
}
