//! Label files against a dataset: which frame an image of the file is ([`import_rows`] matches
//! names to the frames' left images), applying its rows as labels, and listing a dataset's
//! labels for export ([`export_labels`]).
//!
//! Matching: a name is reduced to its path (a Label Studio URL's `?d=` part, `%XX` decoded,
//! `\` read as `/`), and matches the frame whose left image path shares the most trailing path
//! components with it (at least the file name): `left/000001.png`, `000001.png` and
//! `/data/local-files/?d=my-field/left/000001.png` all match `left/000001.png`. A file name
//! Label Studio's upload prefixed with 8 hex digits and `-` (`0a1b2c3d-000001.png`) matches
//! without the prefix when nothing matches with it. Two frames matching equally well is an error.

use std::collections::HashMap;

use adacrop_data::{Dataset, FrameKeypoints, Split};
use adacrop_geometry::KeypointTriple;

use crate::error::{ImageProblem, LabelsError};
use crate::rows::{DrawnRows, ExportImage, ImageSize, RowLabels};

/// What an import did.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ImportReport {
    /// Images in the file.
    pub images: usize,
    /// Frames labelled (indices into the dataset's frames), in file order.
    pub labelled: Vec<usize>,
    /// Images of the file with no row drawn (their frames are left as they were).
    pub without_rows: Vec<String>,
    /// Image names that match no frame of the dataset (nothing is done with them).
    pub unknown: Vec<String>,
    /// Frames whose right-image labels were removed, because their left labels changed (by
    /// more than 1e-6 px) and the right labels belonged to the old ones.
    pub right_cleared: usize,
}

/// Apply the rows of a label file to `dataset`'s left-image labels (in memory; write the
/// dataset afterwards). All or nothing: any image whose rows give no labels (one row only,
/// too few points, parallel rows, rows meeting on or below the bottom row, ...) is an error
/// naming it, and nothing is changed. `context` names the file in errors.
pub fn import_rows(
    dataset: &mut Dataset,
    rows: &[DrawnRows],
    labels: &RowLabels,
    context: &str,
) -> Result<ImportReport, LabelsError> {
    let size = ImageSize {
        width: dataset.rig.camera.width,
        height: dataset.rig.camera.height,
    };
    let index = FrameIndex::new(dataset);
    let mut report = ImportReport {
        images: rows.len(),
        ..ImportReport::default()
    };
    let mut labelled_by: HashMap<usize, &str> = HashMap::new();
    let mut updates: Vec<(usize, KeypointTriple)> = Vec::new();
    for image in rows {
        let image_error = |problem| LabelsError::Image {
            context: context.to_string(),
            image: image.name.clone(),
            problem,
        };
        let Some(frame) = index.find(dataset, &image.name).map_err(image_error)? else {
            report.unknown.push(image.name.clone());
            continue;
        };
        if image.is_empty() {
            report.without_rows.push(image.name.clone());
            continue;
        }
        if let Some(other) = labelled_by.insert(frame, &image.name) {
            return Err(image_error(ImageProblem::Duplicate {
                frame_id: dataset.frames[frame].id.clone(),
                other: other.to_string(),
            }));
        }
        let keypoints = image.keypoints(labels, size).map_err(image_error)?;
        updates.push((frame, keypoints));
    }
    for (frame, left) in updates {
        let old = dataset.frames[frame].keypoints;
        let right = match old {
            Some(FrameKeypoints {
                left: old_left,
                right: Some(right),
            }) if close(&old_left, &left) => Some(right),
            Some(FrameKeypoints { right: Some(_), .. }) => {
                report.right_cleared += 1;
                None
            }
            _ => None,
        };
        dataset.frames[frame].keypoints = Some(FrameKeypoints { left, right });
        report.labelled.push(frame);
    }
    Ok(report)
}

fn close(a: &KeypointTriple, b: &KeypointTriple) -> bool {
    a.to_array()
        .iter()
        .flatten()
        .zip(b.to_array().iter().flatten())
        .all(|(x, y)| (x - y).abs() <= 1e-6)
}

/// How exported images are named in the tool.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ImageNaming {
    /// Prepended to every name (e.g. a Label Studio storage URL prefix).
    pub prefix: String,
    /// Use the left image's file name only, not its path in the dataset folder.
    pub file_name_only: bool,
}

impl ImageNaming {
    /// The name of a frame's left image (`left` is its dataset-relative path).
    pub fn name(&self, left: &str) -> String {
        let path = if self.file_name_only {
            left.rsplit('/').next().unwrap_or(left)
        } else {
            left
        };
        format!("{}{path}", self.prefix)
    }
}

/// The dataset's frames (of `split`, or all), left images, each with its left labels (`None`
/// for an unlabelled frame, which the file lists without rows).
pub fn export_labels(
    dataset: &Dataset,
    split: Option<Split>,
    naming: &ImageNaming,
) -> Vec<ExportImage> {
    dataset
        .frames
        .iter()
        .filter(|f| split.is_none_or(|s| f.split == s))
        .map(|f| ExportImage {
            name: naming.name(&f.left),
            keypoints: f.keypoints.map(|k| k.left),
            score: None,
        })
        .collect()
}

/// Frames by left image file name.
struct FrameIndex {
    by_file_name: HashMap<String, Vec<usize>>,
}

impl FrameIndex {
    fn new(dataset: &Dataset) -> Self {
        let mut by_file_name: HashMap<String, Vec<usize>> = HashMap::new();
        for (i, frame) in dataset.frames.iter().enumerate() {
            if let Some(name) = components(&frame.left).last() {
                by_file_name.entry(name.to_string()).or_default().push(i);
            }
        }
        Self { by_file_name }
    }

    /// The frame an image name is, `None` for an unknown image.
    fn find(&self, dataset: &Dataset, name: &str) -> Result<Option<usize>, ImageProblem> {
        let path = path_of(name);
        let mut parts: Vec<String> = components(&path).map(str::to_string).collect();
        if let Some(found) = self.best(dataset, &parts)? {
            return Ok(Some(found));
        }
        if let Some(last) = parts.last_mut()
            && let Some(stripped) = strip_upload_prefix(last)
        {
            *last = stripped.to_string();
            return self.best(dataset, &parts);
        }
        Ok(None)
    }

    fn best(&self, dataset: &Dataset, parts: &[String]) -> Result<Option<usize>, ImageProblem> {
        let Some(candidates) = parts.last().and_then(|n| self.by_file_name.get(n)) else {
            return Ok(None);
        };
        let shared = |frame: usize| {
            components(&dataset.frames[frame].left)
                .rev()
                .zip(parts.iter().rev())
                .take_while(|(a, b)| a == b)
                .count()
        };
        let best = candidates.iter().map(|&f| shared(f)).max().unwrap_or(0);
        let winners: Vec<usize> = candidates
            .iter()
            .copied()
            .filter(|&f| shared(f) == best)
            .collect();
        match winners[..] {
            [] => Ok(None),
            [one] => Ok(Some(one)),
            _ => Err(ImageProblem::Ambiguous {
                ids: winners
                    .iter()
                    .map(|&f| dataset.frames[f].id.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
            }),
        }
    }
}

/// The path part of an image name: a URL's `?d=` value (Label Studio local files) or its path
/// without query, `%XX` decoded, `\` as `/`.
fn path_of(name: &str) -> String {
    let path = match name.split_once("?d=") {
        Some((_, d)) => d.split('&').next().unwrap_or(d),
        None => name.split(['?', '#']).next().unwrap_or(name),
    };
    percent_decode(path).replace('\\', "/")
}

fn components(path: &str) -> impl DoubleEndedIterator<Item = &str> {
    path.split('/').filter(|c| !c.is_empty() && *c != ".")
}

/// `0a1b2c3d-000001.png` -> `000001.png` (Label Studio's upload prefix).
fn strip_upload_prefix(name: &str) -> Option<&str> {
    let (prefix, rest) = name.split_once('-')?;
    (prefix.len() == 8 && prefix.chars().all(|c| c.is_ascii_hexdigit()) && !rest.is_empty())
        .then_some(rest)
}

fn percent_decode(s: &str) -> String {
    let bytes = s.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        let hex = |b: u8| (b as char).to_digit(16);
        if bytes[i] == b'%'
            && i + 2 < bytes.len()
            && let (Some(h), Some(l)) = (hex(bytes[i + 1]), hex(bytes[i + 2]))
        {
            out.push((h * 16 + l) as u8);
            i += 3;
        } else {
            out.push(bytes[i]);
            i += 1;
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rows::row_polylines;
    use crate::{Format, cvat, label_studio};
    use adacrop_data::Frame;
    use adacrop_geometry::Pose;
    use adacrop_geometry::{Rig, stereo_keypoints};

    fn dataset() -> Result<Dataset, String> {
        let rig = Rig::default_rig();
        let mut frames = Vec::new();
        for (i, offset) in [0.0, 0.1, -0.15, 0.2].iter().enumerate() {
            let k = stereo_keypoints(
                &rig,
                &Pose::from_degrees(*offset, 3.0 * i as f64, 1.0, -2.0),
            )
            .map_err(|e| e.to_string())?;
            frames.push(Frame {
                id: format!("{i:06}"),
                left: format!("left/{i:06}.png"),
                right: Some(format!("right/{i:06}.png")),
                imu_roll_deg: None,
                split: if i < 2 { Split::Val } else { Split::Adapt },
                keypoints: Some(FrameKeypoints {
                    left: k.left,
                    right: k.right,
                }),
                pose: None,
                stamp_ns: None,
            });
        }
        Ok(Dataset {
            format: adacrop_data::FORMAT_VERSION.to_string(),
            name: "t".into(),
            rig,
            frames,
        })
    }

    fn max_difference(a: &Dataset, b: &Dataset) -> f64 {
        a.frames
            .iter()
            .zip(&b.frames)
            .map(|(x, y)| match (x.keypoints, y.keypoints) {
                (Some(x), Some(y)) => x
                    .left
                    .to_array()
                    .iter()
                    .flatten()
                    .zip(y.left.to_array().iter().flatten())
                    .map(|(p, q)| (p - q).abs())
                    .fold(0.0, f64::max),
                (None, None) => 0.0,
                _ => f64::INFINITY,
            })
            .fold(0.0, f64::max)
    }

    #[test]
    fn round_trip_both_formats() -> Result<(), String> {
        let original = dataset()?;
        let labels = RowLabels::default();
        let size = ImageSize {
            width: original.rig.camera.width,
            height: original.rig.camera.height,
        };
        for format in [Format::Cvat, Format::LabelStudio] {
            for naming in [
                ImageNaming::default(),
                ImageNaming {
                    prefix: "/data/local-files/?d=field/".into(),
                    file_name_only: false,
                },
                ImageNaming {
                    prefix: String::new(),
                    file_name_only: true,
                },
            ] {
                let images = export_labels(&original, None, &naming);
                let text = format
                    .write(&images, &labels, size, None)
                    .map_err(|e| e.to_string())?;
                let rows = format
                    .parse(&text, &labels, size, "t")
                    .map_err(|e| e.to_string())?;
                let mut cleared = original.clone();
                for f in &mut cleared.frames {
                    f.keypoints = None;
                }
                let report =
                    import_rows(&mut cleared, &rows, &labels, "t").map_err(|e| e.to_string())?;
                assert_eq!(report.labelled, vec![0, 1, 2, 3], "{format:?} {naming:?}");
                assert!(report.unknown.is_empty());
                let d = max_difference(&original, &cleared);
                assert!(d < 1e-6, "{format:?} {naming:?}: {d} px");
                // Re-importing onto the original keeps its right labels.
                let mut again = original.clone();
                let report =
                    import_rows(&mut again, &rows, &labels, "t").map_err(|e| e.to_string())?;
                assert_eq!(report.right_cleared, 0);
                assert_eq!(
                    again.frames[0].keypoints.map(|k| k.right),
                    original.frames[0].keypoints.map(|k| k.right)
                );
            }
        }
        Ok(())
    }

    fn rows(name: &str, k: &KeypointTriple) -> DrawnRows {
        let size = ImageSize {
            width: 320,
            height: 224,
        };
        let [l, r] = row_polylines(k, size).unwrap_or([[[0.0; 2]; 2]; 2]);
        DrawnRows {
            name: name.into(),
            left: l.to_vec(),
            right: r.to_vec(),
        }
    }

    #[test]
    fn unknown_images_are_reported_and_names_match_loosely() -> Result<(), String> {
        let mut d = dataset()?;
        let k = d.frames[1].keypoints.map(|k| k.left).ok_or("no label")?;
        let file = vec![
            rows("nowhere/zzz.png", &k),
            rows("/data/upload/3/0a1b2c3d-000001.png", &k),
            DrawnRows {
                name: "C:\\field\\left\\000002.png".into(),
                ..DrawnRows::default()
            },
            rows("other.png", &k),
        ];
        let report =
            import_rows(&mut d, &file, &RowLabels::default(), "t").map_err(|e| e.to_string())?;
        assert_eq!(report.images, 4);
        assert_eq!(report.labelled, vec![1]);
        assert_eq!(report.unknown, vec!["nowhere/zzz.png", "other.png"]);
        assert_eq!(report.without_rows, vec!["C:\\field\\left\\000002.png"]);
        Ok(())
    }

    #[test]
    fn one_row_is_an_error_naming_the_image_and_changes_nothing() -> Result<(), String> {
        let mut d = dataset()?;
        let before = d.clone();
        let k = d.frames[0].keypoints.map(|k| k.left).ok_or("no label")?;
        let mut one = rows("000003.png", &k);
        one.right.clear();
        let file = vec![rows("000000.png", &k), one];
        let err = import_rows(&mut d, &file, &RowLabels::default(), "f.xml")
            .err()
            .ok_or("no error")?;
        let text = err.to_string();
        assert!(
            text.contains("f.xml") && text.contains("\"000003.png\"") && text.contains("right_row"),
            "{text}"
        );
        assert!(!text.contains('\n'));
        assert_eq!(d, before);
        Ok(())
    }

    #[test]
    fn parallel_rows_and_duplicates_are_errors() -> Result<(), String> {
        let mut d = dataset()?;
        let parallel = DrawnRows {
            name: "000000.png".into(),
            left: vec![[0.0, 223.0], [100.0, 100.0]],
            right: vec![[300.0, 223.0], [400.0, 100.0]],
        };
        let err = import_rows(&mut d, &[parallel], &RowLabels::default(), "t")
            .err()
            .ok_or("no error")?;
        assert!(err.to_string().contains("parallel"), "{err}");
        let k = d.frames[0].keypoints.map(|k| k.left).ok_or("no label")?;
        let twice = [rows("000000.png", &k), rows("left/000000.png", &k)];
        let err = import_rows(&mut d, &twice, &RowLabels::default(), "t")
            .err()
            .ok_or("no error")?;
        assert!(err.to_string().contains("already labels"), "{err}");
        Ok(())
    }

    #[test]
    fn prediction_exports_are_pre_annotations() -> Result<(), String> {
        let d = dataset()?;
        let size = ImageSize {
            width: 320,
            height: 224,
        };
        let mut images = export_labels(&d, Some(Split::Val), &ImageNaming::default());
        assert_eq!(images.len(), 2);
        images[0].score = Some(0.5);
        let text = label_studio::write(&images, &RowLabels::default(), size, Some("run1"))
            .map_err(|e| e.to_string())?;
        assert!(text.contains("\"predictions\"") && !text.contains("\"annotations\""));
        assert!(text.contains("\"model_version\": \"run1\""));
        // Label Studio never reads predictions as labels.
        let rows = label_studio::parse(&text, &RowLabels::default(), size, "t")
            .map_err(|e| e.to_string())?;
        assert!(rows.iter().all(DrawnRows::is_empty));
        let xml =
            cvat::write(&images, &RowLabels::default(), size, true).map_err(|e| e.to_string())?;
        assert!(xml.contains("source=\"auto\""));
        Ok(())
    }
}
