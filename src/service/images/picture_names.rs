//! Metadata read from the pictures' names, the one rule behind the dashboard's upload form,
//! `ursa image-sets upload` and any client: a picture sent as `…/CLASS/IJ.jpg` (its path
//! relative to the folder above the one chosen) can take its `label` from its folder
//! (`CLASS`) and its `object_id` from its folder and the first N characters of its file stem
//! (`CLASS-I` with N = 1, the tools dataset's layout). Metadata given with the upload wins
//! over what the names say, field by field.

use super::UploadedImage;
use crate::model::ImageMetadata;
use crate::service::UrsaError;

/// Longest object-id prefix a rule may take from a file stem.
pub const MAX_OBJECT_PREFIX: usize = 255;

/// What to read from the pictures' names (nothing by default).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NameRule {
    /// Each picture's `label` is the name of the folder holding it (`label_from_dir`).
    pub label_from_dir: bool,
    /// Each picture's `object_id` is its folder, `-`, and the first N characters of its
    /// file stem (`object_from_name`).
    pub object_from_name: Option<usize>,
}

/// The metadata of an upload: what the client gave (aligned with the pictures) and what to
/// read from the names where it gave nothing.
#[derive(Debug, Clone, Default)]
pub struct UploadMetadata {
    pub given: Option<Vec<ImageMetadata>>,
    pub from_names: NameRule,
}

impl From<Option<Vec<ImageMetadata>>> for UploadMetadata {
    fn from(given: Option<Vec<ImageMetadata>>) -> Self {
        UploadMetadata {
            given,
            from_names: NameRule::default(),
        }
    }
}

impl NameRule {
    /// Parses the `label_from_dir` part or field: `true` or `false`.
    pub fn parse_label_from_dir(text: &str) -> Result<bool, UrsaError> {
        match text.trim() {
            "true" | "1" => Ok(true),
            "false" | "0" | "" => Ok(false),
            other => Err(UrsaError::invalid(
                "label_from_dir",
                format!("must be true or false, got '{other}'"),
            )),
        }
    }

    /// Parses the `object_from_name` part: a count of characters, 0 for none.
    pub fn parse_object_from_name(text: &str) -> Result<Option<usize>, UrsaError> {
        let n: usize = text.trim().parse().map_err(|_| {
            UrsaError::invalid(
                "object_from_name",
                format!(
                    "must be a whole number of characters, got '{}'",
                    text.trim()
                ),
            )
        })?;
        Self::check_object_from_name(n)
    }

    /// A prefix length in 0..=[`MAX_OBJECT_PREFIX`]; 0 reads no object id.
    pub fn check_object_from_name(n: usize) -> Result<Option<usize>, UrsaError> {
        if n > MAX_OBJECT_PREFIX {
            return Err(UrsaError::invalid(
                "object_from_name",
                format!("must be at most {MAX_OBJECT_PREFIX} characters, got {n}"),
            ));
        }
        Ok((n > 0).then_some(n))
    }

    fn is_none(&self) -> bool {
        !self.label_from_dir && self.object_from_name.is_none()
    }

    /// The metadata the rule reads from picture `i`'s name.
    fn read(&self, i: usize, file_name: &str) -> Result<ImageMetadata, UrsaError> {
        let mut parts: Vec<&str> = file_name
            .split(['/', '\\'])
            .filter(|p| !p.is_empty())
            .collect();
        let file = parts.pop().unwrap_or("");
        let folder = parts.pop();
        let stem = match file.rsplit_once('.') {
            Some((stem, _)) if !stem.is_empty() => stem,
            _ => file,
        };
        let mut meta = ImageMetadata::default();
        if self.label_from_dir {
            let Some(folder) = folder else {
                return Err(UrsaError::invalid(
                    "label_from_dir",
                    format!(
                        "image[{i}] '{file_name}' names no folder to take a label from \
                         (send each picture's path, e.g. CLASS/IJ.jpg)"
                    ),
                ));
            };
            meta.label = Some(folder.to_string());
        }
        if let Some(n) = self.object_from_name {
            let prefix: String = stem.chars().take(n).collect();
            meta.object_id = Some(match folder {
                Some(folder) => format!("{folder}-{prefix}"),
                None => prefix,
            });
        }
        Ok(meta)
    }
}

impl UploadMetadata {
    /// The metadata of each picture: the given metadata, its missing `label` and
    /// `object_id` read from the names. None when nothing was given and nothing is read;
    /// given metadata of the wrong length is left for the upload check to refuse.
    pub fn resolve(self, files: &[UploadedImage]) -> Result<Option<Vec<ImageMetadata>>, UrsaError> {
        let UploadMetadata { given, from_names } = self;
        if from_names.is_none() {
            return Ok(given);
        }
        if given.as_ref().is_some_and(|g| g.len() != files.len()) {
            return Ok(given);
        }
        let mut given = given.unwrap_or_else(|| vec![ImageMetadata::default(); files.len()]);
        for (i, (meta, file)) in given.iter_mut().zip(files).enumerate() {
            let read = from_names.read(i, &file.file_name)?;
            if meta.label.is_none() {
                meta.label = read.label;
            }
            if meta.object_id.is_none() {
                meta.object_id = read.object_id;
            }
        }
        Ok(Some(given))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn files(names: &[&str]) -> Vec<UploadedImage> {
        names
            .iter()
            .map(|n| UploadedImage {
                file_name: n.to_string(),
                bytes: Vec::new(),
            })
            .collect()
    }

    #[test]
    fn labels_and_objects_come_from_folders_and_stems_unless_given() {
        let rule = NameRule {
            label_from_dir: true,
            object_from_name: Some(1),
        };
        let given = vec![
            ImageMetadata::default(),
            ImageMetadata {
                label: Some("mug".into()),
                ..Default::default()
            },
            ImageMetadata::default(),
        ];
        let out = UploadMetadata {
            given: Some(given),
            from_names: rule,
        }
        .resolve(&files(&[
            "tools/1/21.jpg",
            "tools/cup/32.png",
            "a\\b\\4.x.jpg",
        ]))
        .unwrap()
        .unwrap();
        let pairs: Vec<(Option<&str>, Option<&str>)> = out
            .iter()
            .map(|m| (m.label.as_deref(), m.object_id.as_deref()))
            .collect();
        assert_eq!(
            pairs,
            [
                (Some("1"), Some("1-2")),
                (Some("mug"), Some("cup-3")),
                (Some("b"), Some("b-4")),
            ]
        );
    }

    #[test]
    fn a_label_needs_a_folder_and_bad_parts_name_their_field() {
        let rule = NameRule {
            label_from_dir: true,
            object_from_name: None,
        };
        let e = UploadMetadata {
            given: None,
            from_names: rule,
        }
        .resolve(&files(&["a/1.jpg", "2.jpg"]))
        .unwrap_err();
        assert!(
            matches!(e, UrsaError::InvalidArgument { ref field, .. } if field == "label_from_dir")
        );
        // Objects only: a file at the top keeps its stem's prefix.
        let out = UploadMetadata {
            given: None,
            from_names: NameRule {
                label_from_dir: false,
                object_from_name: Some(2),
            },
        }
        .resolve(&files(&["123.jpg"]))
        .unwrap()
        .unwrap();
        assert_eq!(out[0].object_id.as_deref(), Some("12"));
        for (r, field) in [
            (
                NameRule::parse_label_from_dir("yes").map(|_| ()),
                "label_from_dir",
            ),
            (
                NameRule::parse_object_from_name("-1").map(|_| ()),
                "object_from_name",
            ),
            (
                NameRule::parse_object_from_name("256").map(|_| ()),
                "object_from_name",
            ),
        ] {
            assert!(matches!(r, Err(UrsaError::InvalidArgument { field: f, .. }) if f == field));
        }
        assert_eq!(NameRule::parse_object_from_name("0").unwrap(), None);
        // No rule, nothing given: nothing to store.
        assert!(
            UploadMetadata::default()
                .resolve(&files(&["x.jpg"]))
                .unwrap()
                .is_none()
        );
    }
}
