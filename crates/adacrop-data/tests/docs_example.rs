//! The `dataset.json` example in docs/datasets.md parses, validates, and its labels are the
//! geometry crate's keypoints of its pose (so the documented numbers cannot drift).

use adacrop_data::{Dataset, Split};
use adacrop_geometry::projection::stereo_keypoints;

type TestResult = Result<(), Box<dyn std::error::Error>>;

fn first_json_block(markdown: &str) -> Option<&str> {
    let start = markdown.find("```json\n")? + "```json\n".len();
    let len = markdown[start..].find("```")?;
    Some(&markdown[start..start + len])
}

#[test]
fn documented_example_is_valid_and_consistent() -> TestResult {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/datasets.md");
    let markdown = std::fs::read_to_string(path)?;
    let json = first_json_block(&markdown).ok_or("no ```json block in docs/datasets.md")?;
    let dataset = Dataset::from_json_str(json, "docs/datasets.md example")?;
    assert_eq!(dataset.frames.len(), 2);
    assert_eq!(dataset.frames[0].split, Split::Adapt);
    let frame = &dataset.frames[1];
    let pose = frame
        .pose
        .ok_or("the example's val frame has a pose")?
        .to_pose();
    let labels = frame
        .keypoints
        .ok_or("the example's val frame is labelled")?;
    let exact = stereo_keypoints(&dataset.rig, &pose)?;
    let right = labels.right.ok_or("right labels")?;
    let exact_right = exact.right.ok_or("stereo rig")?;
    for (doc, truth) in [(labels.left, exact.left), (right, exact_right)] {
        for (p, q) in doc.to_array().iter().zip(truth.to_array()) {
            let err = (p[0] - q[0]).abs().max((p[1] - q[1]).abs());
            assert!(err < 0.1, "documented {p:?} vs geometry {q:?}");
        }
    }
    Ok(())
}
