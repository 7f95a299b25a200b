//! "CVAT for images 1.1" XML: `<image name width height>` elements holding a `<polyline>` per
//! row (or `<points>` shapes along it), `points="x1,y1;x2,y2;..."` in pixels with the image's
//! top-left corner at `(0, 0)`.
//!
//! ```xml
//! <annotations>
//!   <version>1.1</version>
//!   <image id="0" name="left/000000.png" width="320" height="224">
//!     <polyline label="left_row" source="manual" occluded="0" points="10.5,223.5;120,110" z_order="0"/>
//!     <polyline label="right_row" source="manual" occluded="0" points="300,223.5;200,110" z_order="0"/>
//!   </image>
//! </annotations>
//! ```
//!
//! Reading ignores everything else (`<meta>`, other labels and shapes, video `<track>`s).

use std::io::Cursor;

use quick_xml::events::{BytesDecl, BytesStart, BytesText, Event};
use quick_xml::{Reader, Writer, XmlVersion};

use crate::error::{ImageProblem, LabelsError};
use crate::rows::{
    DrawnRows, ExportImage, ImageSize, RowLabels, dataset_from_tool, row_polylines,
    tool_from_dataset,
};

/// The rows drawn per `<image>` of a CVAT XML file, in dataset pixels of `size` (every image
/// must have that size).
pub fn parse(
    text: &str,
    labels: &RowLabels,
    size: ImageSize,
    context: &str,
) -> Result<Vec<DrawnRows>, LabelsError> {
    let mut reader = Reader::from_str(text);
    let mut images = Vec::new();
    // The image being read, and how many polylines of each row it has.
    let mut current: Option<(DrawnRows, [usize; 2])> = None;
    let mut saw_root = false;
    loop {
        let event = reader.read_event().map_err(|e| LabelsError::Xml {
            context: context.to_string(),
            position: reader.error_position(),
            message: e.to_string(),
        })?;
        match event {
            Event::Start(e) | Event::Empty(e) if e.name().as_ref() == "annotations" => {
                saw_root = true;
            }
            Event::Start(ref e) | Event::Empty(ref e) if e.name().as_ref() == "image" => {
                let attrs = Attributes::read(e, context)?;
                let name = attrs.required("name", "<image>", context)?.to_string();
                let image_error = |problem| LabelsError::Image {
                    context: context.to_string(),
                    image: name.clone(),
                    problem,
                };
                let number = |key: &str| -> Result<Option<f64>, LabelsError> {
                    attrs
                        .get(key)
                        .map(|t| {
                            t.trim().parse::<f64>().map_err(|err| {
                                image_error(ImageProblem::Coordinates {
                                    text: t.to_string(),
                                    reason: format!("{key}: {err}"),
                                })
                            })
                        })
                        .transpose()
                };
                if let (Some(w), Some(h)) = (number("width")?, number("height")?)
                    && !size.matches(w, h)
                {
                    return Err(image_error(size.mismatch(w, h)));
                }
                let rows = DrawnRows {
                    name,
                    ..DrawnRows::default()
                };
                if matches!(event, Event::Empty(_)) {
                    images.push(rows);
                } else {
                    current = Some((rows, [0, 0]));
                }
            }
            Event::Start(ref e) | Event::Empty(ref e)
                if matches!(e.name().as_ref(), "polyline" | "points") =>
            {
                let Some((rows, lines)) = current.as_mut() else {
                    continue;
                };
                let attrs = Attributes::read(e, context)?;
                let label = attrs.get("label").unwrap_or_default();
                let side = if label == labels.left {
                    0
                } else if label == labels.right {
                    1
                } else {
                    continue;
                };
                let image_error = |problem| LabelsError::Image {
                    context: context.to_string(),
                    image: rows.name.clone(),
                    problem,
                };
                let points_text = attrs.get("points").unwrap_or_default();
                let points = parse_points(points_text).map_err(image_error)?;
                if e.name().as_ref() == "polyline" {
                    lines[side] += 1;
                    if lines[side] > 1 {
                        return Err(image_error(ImageProblem::SeveralLines {
                            label: label.to_string(),
                            count: lines[side],
                        }));
                    }
                }
                let row = if side == 0 {
                    &mut rows.left
                } else {
                    &mut rows.right
                };
                row.extend(points);
            }
            Event::End(e) if e.name().as_ref() == "image" => {
                if let Some((rows, _)) = current.take() {
                    images.push(rows);
                }
            }
            Event::Eof => break,
            _ => {}
        }
    }
    if !saw_root {
        return Err(LabelsError::Format {
            context: context.to_string(),
            message: "no <annotations> element: not a CVAT for images XML file".to_string(),
        });
    }
    Ok(images)
}

/// `x1,y1;x2,y2;...` (tool pixels) as dataset pixels.
fn parse_points(text: &str) -> Result<Vec<[f64; 2]>, ImageProblem> {
    let bad = |reason: &str| ImageProblem::Coordinates {
        text: text.to_string(),
        reason: reason.to_string(),
    };
    text.split(';')
        .filter(|p| !p.trim().is_empty())
        .map(|pair| {
            let (x, y) = pair
                .split_once(',')
                .ok_or_else(|| bad("expected `x,y` pairs separated by `;`"))?;
            let parse = |s: &str| {
                s.trim()
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| bad("not a finite number"))
            };
            Ok(dataset_from_tool(parse(x)?, parse(y)?))
        })
        .collect()
}

/// An element's attributes, unescaped.
struct Attributes(Vec<(String, String)>);

impl Attributes {
    fn read(e: &BytesStart<'_>, context: &str) -> Result<Self, LabelsError> {
        let format_error = |message: String| LabelsError::Format {
            context: context.to_string(),
            message,
        };
        let mut out = Vec::new();
        for attr in e.attributes() {
            let attr = attr.map_err(|err| format_error(format!("bad attribute: {err}")))?;
            let value = attr
                .normalized_value(XmlVersion::Implicit1_0)
                .map_err(|err| format_error(format!("bad attribute value: {err}")))?;
            out.push((attr.key.as_ref().to_string(), value.into_owned()));
        }
        Ok(Self(out))
    }

    fn get(&self, key: &str) -> Option<&str> {
        self.0
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }

    fn required(&self, key: &str, element: &str, context: &str) -> Result<&str, LabelsError> {
        self.get(key).ok_or_else(|| LabelsError::Format {
            context: context.to_string(),
            message: format!("{element} without a `{key}` attribute"),
        })
    }
}

/// A CVAT for images 1.1 XML file: one `<image>` per entry (named as given, the dataset's size),
/// each row a `<polyline>` ([`row_polylines`]); `source="auto"` for a model's predictions.
pub fn write(
    images: &[ExportImage],
    labels: &RowLabels,
    size: ImageSize,
    predictions: bool,
) -> Result<String, LabelsError> {
    let io = |e: std::io::Error| LabelsError::Write {
        format: "CVAT XML",
        message: e.to_string(),
    };
    let mut writer = Writer::new_with_indent(Cursor::new(Vec::new()), b' ', 2);
    writer
        .write_event(Event::Decl(BytesDecl::new("1.0", Some("utf-8"), None)))
        .map_err(io)?;
    let (width, height) = (size.width.to_string(), size.height.to_string());
    let source = if predictions { "auto" } else { "manual" };
    writer
        .create_element("annotations")
        .write_inner_content(|w| {
            w.create_element("version")
                .write_text_content(BytesText::new("1.1"))?;
            for (id, image) in images.iter().enumerate() {
                let element = w.create_element("image").with_attributes([
                    ("id", id.to_string().as_str()),
                    ("name", image.name.as_str()),
                    ("width", width.as_str()),
                    ("height", height.as_str()),
                ]);
                let rows = image
                    .keypoints
                    .as_ref()
                    .and_then(|k| row_polylines(k, size));
                let Some(rows) = rows else {
                    element.write_empty()?;
                    continue;
                };
                element.write_inner_content(|w| {
                    for (label, row) in [(&labels.left, rows[0]), (&labels.right, rows[1])] {
                        let points = row
                            .iter()
                            .map(|p| {
                                let [x, y] = tool_from_dataset(*p);
                                format!("{x},{y}")
                            })
                            .collect::<Vec<_>>()
                            .join(";");
                        w.create_element("polyline")
                            .with_attributes([
                                ("label", label.as_str()),
                                ("source", source),
                                ("occluded", "0"),
                                ("points", points.as_str()),
                                ("z_order", "0"),
                            ])
                            .write_empty()?;
                    }
                    Ok(())
                })?;
            }
            Ok(())
        })
        .map_err(io)?;
    let mut text =
        String::from_utf8(writer.into_inner().into_inner()).map_err(|e| LabelsError::Write {
            format: "CVAT XML",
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

    const FILE: &str = r#"<?xml version="1.0" encoding="utf-8"?>
<annotations>
  <version>1.1</version>
  <meta><task><name>val block</name></task></meta>
  <image id="0" name="left/000001.png" width="320" height="224">
    <polyline label="left_row" source="manual" occluded="0" points="20.5,223.5;60.5,183.5;100.5,143.5" z_order="0">
    </polyline>
    <polyline label="right_row" source="manual" occluded="0" points="300.5,223.5;260.5,183.5" z_order="0"/>
    <box label="weed" xtl="1" ytl="1" xbr="2" ybr="2"/>
  </image>
  <image id="1" name="000002.png" width="320" height="224">
    <points label="left_row" points="20.5,223.5;100.5,143.5"/>
    <points label="left_row" points="60.5,183.5"/>
    <points label="right_row" points="300.5,223.5;200.5,123.5"/>
  </image>
  <image id="2" name="000003.png" width="320" height="224"/>
</annotations>
"#;

    #[test]
    fn reads_polylines_and_points() -> Result<(), LabelsError> {
        let images = parse(FILE, &RowLabels::default(), SIZE, "t.xml")?;
        assert_eq!(images.len(), 3);
        assert_eq!(images[0].name, "left/000001.png");
        assert_eq!(
            images[0].left,
            vec![[20.0, 223.0], [60.0, 183.0], [100.0, 143.0]]
        );
        assert_eq!(images[0].right, vec![[300.0, 223.0], [260.0, 183.0]]);
        assert_eq!(images[1].left.len(), 3);
        assert!(images[2].is_empty());
        let k = images[0]
            .keypoints(&RowLabels::default(), SIZE)
            .map_err(|problem| LabelsError::Image {
                context: "t".into(),
                image: "0".into(),
                problem,
            })?;
        assert_relative_eq!(k.left_intercept[0], 20.0, epsilon = 1e-9);
        assert_relative_eq!(k.right_intercept[0], 300.0, epsilon = 1e-9);
        assert_relative_eq!(k.vanishing_point[0], 160.0, epsilon = 1e-9);
        assert_relative_eq!(k.vanishing_point[1], 83.0, epsilon = 1e-9);
        Ok(())
    }

    #[test]
    fn custom_labels() -> Result<(), LabelsError> {
        let labels = RowLabels {
            left: "L".into(),
            right: "R".into(),
        };
        let text = FILE.replace("left_row", "L").replace("right_row", "R");
        let images = parse(&text, &labels, SIZE, "t.xml")?;
        assert_eq!(images[0].left.len(), 3);
        // With the default names nothing is a row.
        let images = parse(&text, &RowLabels::default(), SIZE, "t.xml")?;
        assert!(images.iter().all(DrawnRows::is_empty));
        Ok(())
    }

    #[test]
    fn errors_name_the_image() {
        let two_lines = FILE.replace("right_row\" source", "left_row\" source");
        let err = parse(&two_lines, &RowLabels::default(), SIZE, "t.xml");
        assert!(
            matches!(&err, Err(LabelsError::Image { image, problem: ImageProblem::SeveralLines { .. }, .. }) if image == "left/000001.png"),
            "{err:?}"
        );
        let wrong_size = FILE.replace(
            "width=\"320\" height=\"224\">\n    <points",
            "width=\"640\" height=\"448\">\n    <points",
        );
        let err = parse(&wrong_size, &RowLabels::default(), SIZE, "t.xml");
        assert!(
            matches!(&err, Err(LabelsError::Image { image, problem: ImageProblem::Size { .. }, .. }) if image == "000002.png"),
            "{err:?}"
        );
        let bad_points = FILE.replace("300.5,223.5;260.5", "300.5;260.5");
        let err = parse(&bad_points, &RowLabels::default(), SIZE, "t.xml");
        assert!(
            matches!(
                &err,
                Err(LabelsError::Image {
                    problem: ImageProblem::Coordinates { .. },
                    ..
                })
            ),
            "{err:?}"
        );
        assert!(matches!(
            parse("<annotations><image", &RowLabels::default(), SIZE, "t.xml"),
            Err(LabelsError::Xml { .. })
        ));
        assert!(matches!(
            parse("<root/>", &RowLabels::default(), SIZE, "t.xml"),
            Err(LabelsError::Format { .. })
        ));
    }
}
