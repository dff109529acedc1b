//! Frame ingest: list the frames of a folder and pair them with POS records by name.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::FrontendError;
use crate::io::pos::PosFile;

/// File name extensions taken as frames (compared case-insensitively).
pub const FRAME_EXTENSIONS: [&str; 5] = ["jpg", "jpeg", "png", "tif", "tiff"];

/// Frames (plain files with a frame extension) directly in `dir`, sorted by file name.
pub fn list_frames(dir: &Path) -> Result<Vec<PathBuf>, FrontendError> {
    let rd = std::fs::read_dir(dir).map_err(|e| FrontendError::io(dir, e))?;
    let mut out = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| FrontendError::io(dir, e))?;
        let path = entry.path();
        let is_frame = path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| FRAME_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
            .unwrap_or(false);
        if is_frame && path.is_file() {
            out.push(path);
        }
    }
    out.sort_by(|a, b| a.file_name().cmp(&b.file_name()));
    Ok(out)
}

/// How frame files are named in the POS `image` column.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NameMatchConfig {
    /// Templates tried in order; `{stem}` is the file name without extension, `{name}` the
    /// full file name. Default `["{stem}", "{name}"]`: POS `image` equals the stem, or the
    /// full file name.
    pub patterns: Vec<String>,
    /// Compare names case-sensitively (default true).
    pub case_sensitive: bool,
}

impl Default for NameMatchConfig {
    fn default() -> Self {
        Self { patterns: vec!["{stem}".into(), "{name}".into()], case_sensitive: true }
    }
}

/// A frame with its POS record.
#[derive(Clone, Debug, PartialEq)]
pub struct MatchedFrame {
    pub path: PathBuf,
    /// Index into `PosFile::records`.
    pub pos_index: usize,
}

/// The outcome of pairing frames with POS records; nothing is dropped silently.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Ingest {
    /// In frame (file name) order.
    pub matched: Vec<MatchedFrame>,
    pub frames_without_pos: Vec<PathBuf>,
    /// POS `image` names with no frame, in POS file order.
    pub pos_without_frames: Vec<String>,
}

/// Pairs frames with POS records. Errors when a template lacks a placeholder, or when two
/// frames would take the same POS record (e.g. `a.jpg` and `a.tif` against POS image `a`).
pub fn match_frames(frames: &[PathBuf], pos: &PosFile, cfg: &NameMatchConfig) -> Result<Ingest, FrontendError> {
    if cfg.patterns.is_empty() {
        return Err(FrontendError::Config("name matching needs at least one pattern".into()));
    }
    for p in &cfg.patterns {
        if !p.contains("{stem}") && !p.contains("{name}") {
            return Err(FrontendError::Config(format!("name pattern `{p}` contains neither {{stem}} nor {{name}}")));
        }
    }
    let norm = |s: &str| {
        if cfg.case_sensitive {
            s.to_string()
        } else {
            s.to_lowercase()
        }
    };
    let mut by_name: HashMap<String, usize> = HashMap::new();
    for (i, r) in pos.records.iter().enumerate() {
        if let Some(j) = by_name.insert(norm(&r.image), i) {
            return Err(FrontendError::Ingest(format!(
                "POS images `{}` and `{}` are the same name when compared case-insensitively",
                pos.records[j].image, r.image
            )));
        }
    }
    let mut taken: HashMap<usize, &Path> = HashMap::new();
    let mut out = Ingest::default();
    for f in frames {
        let name = f.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let stem = f.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let hit = cfg.patterns.iter().find_map(|p| {
            let key = p.replace("{stem}", &stem).replace("{name}", &name);
            by_name.get(&norm(&key)).copied()
        });
        match hit {
            Some(i) => {
                if let Some(prev) = taken.insert(i, f) {
                    return Err(FrontendError::Ingest(format!(
                        "frames {} and {} both match POS image `{}`",
                        prev.display(),
                        f.display(),
                        pos.records[i].image
                    )));
                }
                out.matched.push(MatchedFrame { path: f.clone(), pos_index: i });
            }
            None => out.frames_without_pos.push(f.clone()),
        }
    }
    out.pos_without_frames =
        pos.records.iter().enumerate().filter(|(i, _)| !taken.contains_key(i)).map(|(_, r)| r.image.clone()).collect();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Mat3, Vec3};
    use crate::io::pos::PosRecord;

    fn pos(names: &[&str]) -> PosFile {
        PosFile {
            records: names
                .iter()
                .enumerate()
                .map(|(i, n)| PosRecord {
                    image: n.to_string(),
                    line: i as u64 + 2,
                    position_m: Vec3::zeros(),
                    body_to_ground: Mat3::identity(),
                    sigma_position_m: None,
                    sigma_attitude_arcsec: None,
                })
                .collect(),
            frame: None,
            warnings: vec![],
        }
    }

    #[test]
    fn lists_frames_sorted_and_filtered() {
        let d = tempfile::tempdir().unwrap();
        for n in ["b.JPG", "a.tif", "c.png", "notes.txt", "d.jpeg", "e.TIFF"] {
            std::fs::write(d.path().join(n), b"x").unwrap();
        }
        std::fs::create_dir(d.path().join("sub.jpg")).unwrap();
        let names: Vec<String> =
            list_frames(d.path()).unwrap().iter().map(|p| p.file_name().unwrap().to_string_lossy().into()).collect();
        assert_eq!(names, ["a.tif", "b.JPG", "c.png", "d.jpeg", "e.TIFF"]);
        assert!(list_frames(&d.path().join("missing")).unwrap_err().to_string().contains("missing"));
    }

    #[test]
    fn matches_by_stem_or_full_name_and_reports_the_rest() {
        let frames: Vec<PathBuf> = ["/x/a.jpg", "/x/b.jpg", "/x/c.jpg"].iter().map(PathBuf::from).collect();
        let p = pos(&["a", "b.jpg", "z"]);
        let r = match_frames(&frames, &p, &NameMatchConfig::default()).unwrap();
        assert_eq!(
            r.matched,
            vec![
                MatchedFrame { path: "/x/a.jpg".into(), pos_index: 0 },
                MatchedFrame { path: "/x/b.jpg".into(), pos_index: 1 }
            ]
        );
        assert_eq!(r.frames_without_pos, vec![PathBuf::from("/x/c.jpg")]);
        assert_eq!(r.pos_without_frames, vec!["z".to_string()]);
    }

    #[test]
    fn custom_patterns_case_and_conflicts() {
        let frames: Vec<PathBuf> = ["/x/A.JPG", "/x/A.tif"].iter().map(PathBuf::from).collect();
        let p = pos(&["img_a"]);
        let cfg = NameMatchConfig { patterns: vec!["img_{stem}".into()], case_sensitive: false };
        let e = match_frames(&frames, &p, &cfg).unwrap_err().to_string();
        assert!(e.contains("both match POS image `img_a`"), "{e}");
        let r = match_frames(&frames[..1], &p, &cfg).unwrap();
        assert_eq!(r.matched.len(), 1);
        let cs = NameMatchConfig { case_sensitive: true, ..cfg };
        assert_eq!(match_frames(&frames[..1], &p, &cs).unwrap().matched.len(), 0);
        let bad = NameMatchConfig { patterns: vec!["fixed".into()], case_sensitive: true };
        assert!(match_frames(&frames, &p, &bad).is_err());
    }
}
