//! `write_predictions_mcap`: the file reads back with the `mcap` crate, with the topics,
//! schemas, encodings, stamps and annotation JSON written.

use std::collections::BTreeMap;

use adacrop_bag::foxglove::{
    ANNOTATIONS_SCHEMA, ANNOTATIONS_TOPIC, FramePrediction, ROWS_SCHEMA, ROWS_TOPIC,
    write_predictions_mcap,
};

type R = Result<(), Box<dyn std::error::Error>>;

fn predictions() -> Vec<FramePrediction> {
    (0..3)
        .map(|i| FramePrediction {
            frame_id: format!("f{i}"),
            stamp_ns: 1_700_000_000_123_456_789 + i * 50_000_000,
            keypoints: [
                [320.0 + i as f64, 100.5],
                [80.25, 479.0],
                [560.0 - i as f64, 479.0],
            ],
            confidence: [0.9, 0.8, 0.7],
            heading_deg: Some(1.5),
            lateral_offset_m: if i == 1 { None } else { Some(-0.02) },
        })
        .collect()
}

#[test]
fn predictions_read_back_from_the_mcap() -> R {
    let tmp = tempfile::tempdir()?;
    let path = tmp.path().join("pred.mcap");
    let preds = predictions();
    write_predictions_mcap(&path, &preds)?;
    // Only the file itself is left in the folder (the temporary one was renamed).
    assert_eq!(std::fs::read_dir(tmp.path())?.count(), 1);
    let bytes = std::fs::read(&path)?;

    let mut by_topic: BTreeMap<String, Vec<(u64, u64, serde_json::Value)>> = BTreeMap::new();
    let mut schemas = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes)? {
        let m = m?;
        let schema = m.channel.schema.as_ref().ok_or("channel without schema")?;
        assert_eq!(schema.encoding, "jsonschema");
        let _: serde_json::Value = serde_json::from_slice(&schema.data)?;
        assert_eq!(m.channel.message_encoding, "json");
        schemas.insert(m.channel.topic.clone(), schema.name.clone());
        by_topic.entry(m.channel.topic.clone()).or_default().push((
            m.log_time,
            m.publish_time,
            serde_json::from_slice(&m.data)?,
        ));
    }
    assert_eq!(by_topic.len(), 2, "two channels");
    assert_eq!(schemas[ANNOTATIONS_TOPIC], ANNOTATIONS_SCHEMA);
    assert_eq!(schemas[ROWS_TOPIC], ROWS_SCHEMA);
    assert_eq!(ANNOTATIONS_SCHEMA, "foxglove.ImageAnnotations");
    for topic in [ANNOTATIONS_TOPIC, ROWS_TOPIC] {
        let msgs = &by_topic[topic];
        assert_eq!(msgs.len(), 3, "{topic}");
        for ((log, publish, _), p) in msgs.iter().zip(&preds) {
            assert_eq!(*log, p.stamp_ns as u64);
            assert_eq!(*publish, p.stamp_ns as u64);
        }
    }

    // The second frame's annotations: three points, then the two row lines to the VP.
    let ann = &by_topic[ANNOTATIONS_TOPIC][1].2;
    let p = &preds[1];
    let xy = |v: &serde_json::Value| -> Result<[f64; 2], Box<dyn std::error::Error>> {
        Ok([v["x"].as_f64().ok_or("x")?, v["y"].as_f64().ok_or("y")?])
    };
    let groups = ann["points"].as_array().ok_or("points")?;
    assert_eq!(groups.len(), 2);
    let points = &groups[0];
    assert_eq!(points["type"], 1, "POINTS");
    assert_eq!(points["timestamp"]["sec"], 1_700_000_000);
    assert_eq!(points["timestamp"]["nsec"], 173_456_789);
    assert!(points["thickness"].as_f64().ok_or("thickness")? > 0.0);
    for key in ["outline_color", "fill_color"] {
        for c in ["r", "g", "b", "a"] {
            assert!(points[key][c].is_number(), "{key}.{c}");
        }
    }
    let got: Vec<[f64; 2]> = points["points"]
        .as_array()
        .ok_or("points")?
        .iter()
        .map(xy)
        .collect::<Result<_, _>>()?;
    assert_eq!(got, p.keypoints.to_vec());
    let lines = &groups[1];
    assert_eq!(lines["type"], 4, "LINE_LIST");
    let got: Vec<[f64; 2]> = lines["points"]
        .as_array()
        .ok_or("points")?
        .iter()
        .map(xy)
        .collect::<Result<_, _>>()?;
    let [vp, left, right] = p.keypoints;
    assert_eq!(got, vec![left, vp, right, vp]);
    assert_eq!(ann["circles"].as_array().map(Vec::len), Some(0));
    assert_eq!(ann["texts"].as_array().map(Vec::len), Some(0));

    // The row estimate carries the prediction's values, null where unknown.
    let row = &by_topic[ROWS_TOPIC][1].2;
    assert_eq!(row["frame_id"], "f1");
    assert_eq!(xy(&row["vanishing_point"])?, vp);
    assert_eq!(row["confidence"][2], 0.7);
    assert_eq!(row["heading_deg"], 1.5);
    assert!(row["lateral_offset_m"].is_null());
    assert_eq!(by_topic[ROWS_TOPIC][0].2["lateral_offset_m"], -0.02);
    Ok(())
}

#[test]
fn a_missing_folder_or_a_negative_stamp_is_an_error() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let path = tmp.path().join("no-such-dir").join("x.mcap");
    let err = write_predictions_mcap(&path, &predictions()).expect_err("missing folder");
    assert!(err.to_string().contains("cannot write"), "{err}");
    assert!(!path.exists());
    let mut bad = predictions();
    bad[2].stamp_ns = -1;
    let err = write_predictions_mcap(&tmp.path().join("y.mcap"), &bad).expect_err("negative");
    assert!(err.to_string().contains("frame f2"), "{err}");
    assert_eq!(
        std::fs::read_dir(tmp.path()).map(|d| d.count()).ok(),
        Some(0)
    );
}
