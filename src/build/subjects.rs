//! The subject list of a build (`subjects.toml`):
//!
//! ```toml
//! [[subject]]
//! id = "s000"              # subject id (SPEC.md §4.1 naming rule)
//! workspace = "s000"       # COLMAP workspace, relative to the list's directory
//! frontal = "cam_08.png"   # optional: the frontal image's name
//! split = "train"          # train | test | holdout (default train)
//! keypoints = "kp.txt"     # optional: keypoints file for the frontal image
//! ```

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::error::{Error, Result};
use crate::format::check_subject_id;
use crate::format::Split;

/// One subject to build.
#[derive(Clone, Debug, PartialEq)]
pub struct SubjectSpec {
    /// Subject id.
    pub id: String,
    /// Its COLMAP workspace (absolute, or relative to the current directory).
    pub workspace: PathBuf,
    /// The frontal image's name; `None` = choose by the mean point normal.
    pub frontal: Option<String>,
    /// Split.
    pub split: Split,
    /// A keypoints file for the frontal image (instead of the built-in detector).
    pub keypoints: Option<PathBuf>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawList {
    subject: Vec<RawSubject>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSubject {
    id: String,
    workspace: PathBuf,
    frontal: Option<String>,
    split: Option<String>,
    keypoints: Option<PathBuf>,
}

/// Reads a subject list; relative paths are resolved against the list's directory.
pub fn read_subjects(path: &Path) -> Result<Vec<SubjectSpec>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let raw: RawList = toml::from_str(&text).map_err(|e| {
        let record = e
            .span()
            .map(|s| {
                format!(
                    "line {}",
                    text[..s.start.min(text.len())].lines().count().max(1)
                )
            })
            .unwrap_or_else(|| "document".into());
        Error::parse(path, record, e.message())
    })?;
    let base = path.parent().unwrap_or(Path::new("."));
    let mut out: Vec<SubjectSpec> = Vec::with_capacity(raw.subject.len());
    for (i, s) in raw.subject.into_iter().enumerate() {
        let record = format!("subject {} ({:?})", i + 1, s.id);
        check_subject_id(&s.id).map_err(|e| Error::parse(path, &record, e))?;
        if out.iter().any(|o| o.id == s.id) {
            return Err(Error::parse(path, &record, "subject id listed twice"));
        }
        let split = match s.split.as_deref() {
            None => Split::Train,
            Some(text) => Split::parse(text).ok_or_else(|| {
                Error::parse(
                    path,
                    &record,
                    format!("split {text:?} is not train|test|holdout"),
                )
            })?,
        };
        out.push(SubjectSpec {
            id: s.id,
            workspace: base.join(s.workspace),
            frontal: s.frontal,
            split,
            keypoints: s.keypoints.map(|k| base.join(k)),
        });
    }
    out.sort_by(|a, b| a.id.cmp(&b.id));
    Ok(out)
}
