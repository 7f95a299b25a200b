//! Label Studio's JSON export: an array of tasks, each with `data.image` (the image's URL) and
//! `annotations[].result[]`. A row is a `vectorlabels` result (Label Studio 1.23+, the
//! `VectorLabels` tag: `value.vertices[]` with `x`, `y`) or two or more `keypointlabels`
//! results (`value.x`, `value.y`) carrying the row's label; coordinates are in percent of the
//! image's width and height.
//!
//! ```json
//! [{"data": {"image": "/data/local-files/?d=my-field/left/000001.png"},
//!   "annotations": [{"result": [
//!     {"type": "vectorlabels", "from_name": "rows", "to_name": "image",
//!      "original_width": 320, "original_height": 224, "image_rotation": 0,
//!      "value": {"vertices": [{"id": "a", "x": 6.4, "y": 99.8}, {"id": "b", "prevPointId": "a", "x": 37.6, "y": 49.3}],
//!                "closed": false, "vectorlabels": ["left_row"]}}]}]}]
//! ```
//!
//! Reading takes each task's first annotation that was not cancelled (predictions are never
//! read as labels), ignores other result types and labels, and uses a vertex's position only
//! (Bézier control points are ignored: a crop row is drawn straight). The labelling config that
//! the export is written for (`from_name` `rows`, `to_name` `image`) is in docs/real-data.md.

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{ImageProblem, LabelsError};
use crate::rows::{
    DrawnRows, ExportImage, ImageSize, RowLabels, dataset_from_tool, row_polylines,
    tool_from_dataset,
};

/// The `from_name` of exported results: the `VectorLabels` tag's name in the labelling config.
pub const FROM_NAME: &str = "rows";
/// The `to_name` of exported results: the `Image` tag's name in the labelling config.
pub const TO_NAME: &str = "image";

#[derive(Debug, Deserialize)]
struct Task {
    #[serde(default)]
    id: Option<Value>,
    #[serde(default)]
    data: serde_json::Map<String, Value>,
    #[serde(default)]
    annotations: Vec<Annotation>,
}

#[derive(Debug, Deserialize)]
struct Annotation {
    #[serde(default)]
    result: Vec<ResultItem>,
    #[serde(default)]
    was_cancelled: bool,
}

#[derive(Debug, Deserialize)]
struct ResultItem {
    #[serde(rename = "type", default)]
    kind: String,
    #[serde(default)]
    value: Value,
    #[serde(default)]
    original_width: Option<f64>,
    #[serde(default)]
    original_height: Option<f64>,
    #[serde(default)]
    image_rotation: Option<f64>,
}

#[derive(Debug, Deserialize)]
struct VectorValue {
    #[serde(default)]
    vertices: Vec<Vertex>,
    #[serde(default)]
    vectorlabels: Vec<String>,
}

#[derive(Debug, Deserialize)]
struct Vertex {
    x: f64,
    y: f64,
}

#[derive(Debug, Deserialize)]
struct KeypointValue {
    x: f64,
    y: f64,
    #[serde(default)]
    keypointlabels: Vec<String>,
}

/// The rows drawn per task of a Label Studio JSON export, in dataset pixels of `size`.
pub fn parse(
    text: &str,
    labels: &RowLabels,
    size: ImageSize,
    context: &str,
) -> Result<Vec<DrawnRows>, LabelsError> {
    let json_error = |message: String| LabelsError::Json {
        context: context.to_string(),
        message,
    };
    let value: Value = serde_json::from_str(text).map_err(|e| json_error(e.to_string()))?;
    // An export is an array of tasks; a single task object is read as one.
    let tasks: Vec<Task> = match value {
        Value::Array(_) => serde_json::from_value(value),
        _ => serde_json::from_value(value).map(|t| vec![t]),
    }
    .map_err(|e| json_error(format!("not a list of tasks: {e}")))?;
    tasks
        .iter()
        .enumerate()
        .map(|(index, task)| read_task(task, index, labels, size, context))
        .collect()
}

fn read_task(
    task: &Task,
    index: usize,
    labels: &RowLabels,
    size: ImageSize,
    context: &str,
) -> Result<DrawnRows, LabelsError> {
    // `data.image`, or else the task's only string field (another `value="$..."` name).
    let strings: Vec<&str> = task.data.values().filter_map(Value::as_str).collect();
    let name = match (task.data.get("image").and_then(Value::as_str), &strings[..]) {
        (Some(image), _) => image,
        (None, [only]) => only,
        _ => {
            let id = task
                .id
                .as_ref()
                .map_or_else(|| format!("#{index}"), Value::to_string);
            return Err(LabelsError::Format {
                context: context.to_string(),
                message: format!("task {id} has no `data.image`"),
            });
        }
    };
    let image_error = |problem| LabelsError::Image {
        context: context.to_string(),
        image: name.to_string(),
        problem,
    };
    let mut rows = DrawnRows {
        name: name.to_string(),
        ..DrawnRows::default()
    };
    let Some(annotation) = task.annotations.iter().find(|a| !a.was_cancelled) else {
        return Ok(rows);
    };
    let mut lines = [0usize; 2];
    let side_of = |names: &[String]| {
        if names.contains(&labels.left) {
            Some(0)
        } else if names.contains(&labels.right) {
            Some(1)
        } else {
            None
        }
    };
    let percent = |x: f64, y: f64| -> Result<[f64; 2], ImageProblem> {
        if !(x.is_finite() && y.is_finite()) {
            return Err(ImageProblem::Coordinates {
                text: format!("x {x}, y {y}"),
                reason: "not finite".to_string(),
            });
        }
        Ok(dataset_from_tool(
            x / 100.0 * f64::from(size.width),
            y / 100.0 * f64::from(size.height),
        ))
    };
    for item in &annotation.result {
        let (side, points) = match item.kind.as_str() {
            "vectorlabels" => {
                let value: VectorValue =
                    serde_json::from_value(item.value.clone()).map_err(|e| {
                        image_error(ImageProblem::Coordinates {
                            text: item.value.to_string(),
                            reason: e.to_string(),
                        })
                    })?;
                let Some(side) = side_of(&value.vectorlabels) else {
                    continue;
                };
                lines[side] += 1;
                if lines[side] > 1 {
                    let label = if side == 0 {
                        &labels.left
                    } else {
                        &labels.right
                    };
                    return Err(image_error(ImageProblem::SeveralLines {
                        label: label.clone(),
                        count: lines[side],
                    }));
                }
                let points = value
                    .vertices
                    .iter()
                    .map(|v| percent(v.x, v.y))
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(image_error)?;
                (side, points)
            }
            "keypointlabels" => {
                let value: KeypointValue =
                    serde_json::from_value(item.value.clone()).map_err(|e| {
                        image_error(ImageProblem::Coordinates {
                            text: item.value.to_string(),
                            reason: e.to_string(),
                        })
                    })?;
                let Some(side) = side_of(&value.keypointlabels) else {
                    continue;
                };
                (side, vec![percent(value.x, value.y).map_err(image_error)?])
            }
            _ => continue,
        };
        if let Some(degrees) = item.image_rotation.filter(|d| *d != 0.0) {
            return Err(image_error(ImageProblem::Rotated { degrees }));
        }
        if let (Some(w), Some(h)) = (item.original_width, item.original_height)
            && !size.matches(w, h)
        {
            return Err(image_error(size.mismatch(w, h)));
        }
        if side == 0 {
            rows.left.extend(points);
        } else {
            rows.right.extend(points);
        }
    }
    Ok(rows)
}

#[derive(Serialize)]
struct OutTask<'a> {
    data: OutData<'a>,
    #[serde(skip_serializing_if = "Option::is_none")]
    annotations: Option<[OutResults<'a>; 1]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    predictions: Option<[OutResults<'a>; 1]>,
}

#[derive(Serialize)]
struct OutData<'a> {
    image: &'a str,
}

#[derive(Serialize)]
struct OutResults<'a> {
    #[serde(skip_serializing_if = "Option::is_none")]
    model_version: Option<&'a str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    score: Option<f64>,
    result: Vec<Value>,
}

/// A Label Studio task list: one task per image (`data.image` = the name), each row a
/// `vectorlabels` result ([`row_polylines`]), as the task's annotation, or, when `predictions`
/// names a model, as its prediction (pre-annotations a person then corrects).
pub fn write(
    images: &[ExportImage],
    labels: &RowLabels,
    size: ImageSize,
    predictions: Option<&str>,
) -> Result<String, LabelsError> {
    let (w, h) = (f64::from(size.width), f64::from(size.height));
    let tasks: Vec<OutTask> = images
        .iter()
        .enumerate()
        .map(|(index, image)| {
            let rows = image
                .keypoints
                .as_ref()
                .and_then(|k| row_polylines(k, size));
            let result: Vec<Value> = rows
                .into_iter()
                .flat_map(|[left, right]| [(&labels.left, left, 'l'), (&labels.right, right, 'r')])
                .map(|(label, row, tag)| {
                    let vertices: Vec<Value> = row
                        .iter()
                        .enumerate()
                        .map(|(i, p)| {
                            let [x, y] = tool_from_dataset(*p);
                            let id = format!("{tag}{index}-{i}");
                            let previous = (i > 0).then(|| format!("{tag}{index}-{}", i - 1));
                            serde_json::json!({
                                "id": id, "x": x / w * 100.0, "y": y / h * 100.0,
                                "prevPointId": previous, "isBezier": false,
                            })
                        })
                        .collect();
                    serde_json::json!({
                        "id": format!("{tag}{index}"),
                        "type": "vectorlabels",
                        "from_name": FROM_NAME,
                        "to_name": TO_NAME,
                        "original_width": size.width,
                        "original_height": size.height,
                        "image_rotation": 0,
                        "value": {"vertices": vertices, "closed": false, "vectorlabels": [label]},
                    })
                })
                .collect();
            let results = [OutResults {
                model_version: predictions,
                score: predictions.and(image.score),
                result,
            }];
            let (annotations, predicted) = match (results[0].result.is_empty(), predictions) {
                (true, _) => (None, None),
                (false, None) => (Some(results), None),
                (false, Some(_)) => (None, Some(results)),
            };
            OutTask {
                data: OutData { image: &image.name },
                annotations,
                predictions: predicted,
            }
        })
        .collect();
    let mut text = serde_json::to_string_pretty(&tasks).map_err(|e| LabelsError::Write {
        format: "Label Studio JSON",
        message: e.to_string(),
    })?;
    text.push('\n');
    Ok(text)
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    const SIZE: ImageSize = ImageSize {
        width: 320,
        height: 224,
    };

    /// x% = (u + 0.5) / 320 * 100, y% = (v + 0.5) / 224 * 100.
    fn pct(u: f64, v: f64) -> (f64, f64) {
        ((u + 0.5) / 3.2, (v + 0.5) / 2.24)
    }

    fn vector_task(name: &str, rows: &[(&str, &[(f64, f64)])]) -> Value {
        let result: Vec<Value> = rows
            .iter()
            .map(|(label, points)| {
                let vertices: Vec<Value> = points
                    .iter()
                    .map(|(u, v)| {
                        let (x, y) = pct(*u, *v);
                        serde_json::json!({"id": "p", "x": x, "y": y, "isBezier": false})
                    })
                    .collect();
                serde_json::json!({"type": "vectorlabels", "from_name": "rows", "to_name": "image",
                    "original_width": 320, "original_height": 224, "image_rotation": 0,
                    "value": {"vertices": vertices, "closed": false, "vectorlabels": [label]}})
            })
            .collect();
        serde_json::json!({"id": 7, "data": {"image": name},
            "annotations": [{"id": 1, "was_cancelled": false, "result": result}],
            "predictions": []})
    }

    #[test]
    fn reads_vector_labels() -> Result<(), LabelsError> {
        let task = vector_task(
            "/data/upload/1/0a1b2c3d-000001.png",
            &[
                ("left_row", &[(20.0, 223.0), (100.0, 143.0)]),
                (
                    "right_row",
                    &[(300.0, 223.0), (260.0, 183.0), (200.0, 123.0)],
                ),
            ],
        );
        let text = serde_json::to_string(&[task]).map_err(|e| LabelsError::Json {
            context: "t".into(),
            message: e.to_string(),
        })?;
        let images = parse(&text, &RowLabels::default(), SIZE, "t.json")?;
        assert_eq!(images.len(), 1);
        assert_eq!(images[0].name, "/data/upload/1/0a1b2c3d-000001.png");
        assert_eq!(images[0].right.len(), 3);
        assert_relative_eq!(images[0].left[1][0], 100.0, epsilon = 1e-9);
        assert_relative_eq!(images[0].left[1][1], 143.0, epsilon = 1e-9);
        Ok(())
    }

    #[test]
    fn reads_keypoint_labels() -> Result<(), LabelsError> {
        let point = |label: &str, u: f64, v: f64| {
            let (x, y) = pct(u, v);
            serde_json::json!({"type": "keypointlabels", "original_width": 320,
                "original_height": 224, "value": {"x": x, "y": y, "width": 0.5,
                "keypointlabels": [label]}})
        };
        let text = serde_json::json!([
            {"data": {"img": "000004.png"}, "annotations": [
                {"was_cancelled": true, "result": []},
                {"result": [point("left_row", 20.0, 223.0), point("left_row", 60.0, 183.0),
                            point("left_row", 100.0, 143.0), point("right_row", 300.0, 223.0),
                            point("right_row", 200.0, 123.0), point("weed", 5.0, 5.0)]}]},
            {"data": {"image": "000005.png"}}
        ])
        .to_string();
        let images = parse(&text, &RowLabels::default(), SIZE, "t.json")?;
        assert_eq!(images.len(), 2);
        assert_eq!(images[0].name, "000004.png");
        assert_eq!(images[0].left.len(), 3);
        assert_eq!(images[0].right.len(), 2);
        assert!(images[1].is_empty());
        let k = images[0]
            .keypoints(&RowLabels::default(), SIZE)
            .map_err(|problem| LabelsError::Image {
                context: "t".into(),
                image: "0".into(),
                problem,
            })?;
        assert_relative_eq!(k.vanishing_point[0], 160.0, epsilon = 1e-9);
        assert_relative_eq!(k.vanishing_point[1], 83.0, epsilon = 1e-9);
        Ok(())
    }

    #[test]
    fn errors_name_the_image() {
        let two = vector_task(
            "a.png",
            &[
                ("left_row", &[(20.0, 223.0), (100.0, 143.0)]),
                ("left_row", &[(20.0, 223.0), (100.0, 143.0)]),
            ],
        );
        let err = parse(
            &Value::Array(vec![two]).to_string(),
            &RowLabels::default(),
            SIZE,
            "t",
        );
        assert!(
            matches!(&err, Err(LabelsError::Image { image, problem: ImageProblem::SeveralLines { .. }, .. }) if image == "a.png"),
            "{err:?}"
        );
        let rotated = vector_task("b.png", &[("left_row", &[(20.0, 223.0), (100.0, 143.0)])])
            .to_string()
            .replace("\"image_rotation\":0", "\"image_rotation\":90");
        let err = parse(&rotated, &RowLabels::default(), SIZE, "t");
        assert!(
            matches!(
                &err,
                Err(LabelsError::Image {
                    problem: ImageProblem::Rotated { .. },
                    ..
                })
            ),
            "{err:?}"
        );
        assert!(matches!(
            parse("[{", &RowLabels::default(), SIZE, "t"),
            Err(LabelsError::Json { .. })
        ));
        assert!(matches!(
            parse("[{\"data\": {}}]", &RowLabels::default(), SIZE, "t"),
            Err(LabelsError::Format { .. })
        ));
    }
}
