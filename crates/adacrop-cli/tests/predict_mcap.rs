//! `adacrop predict --mcap`: the left images' predictions as an MCAP file for Foxglove, on a
//! tiny synthetic set (4 frames, 2 in val) and a 1-epoch checkpoint.

#[path = "../../../tests/common/mod.rs"]
mod common;

use std::collections::BTreeMap;
use std::path::Path;

use common::{R, Res, adacrop, fails_cleanly, read_json, s, tiny_source};

/// Per topic: (log time, message JSON), in file order.
fn read_mcap(path: &Path) -> Res<BTreeMap<String, Vec<(u64, serde_json::Value)>>> {
    let bytes = std::fs::read(path)?;
    let mut by_topic: BTreeMap<String, Vec<(u64, serde_json::Value)>> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes)? {
        let m = m?;
        assert_eq!(m.channel.message_encoding, "json");
        by_topic
            .entry(m.channel.topic.clone())
            .or_default()
            .push((m.log_time, serde_json::from_slice(&m.data)?));
    }
    Ok(by_topic)
}

#[test]
fn predict_writes_an_mcap_of_the_left_predictions() -> R {
    let tmp = tempfile::tempdir()?;
    let root = tmp.path();
    let (data, run) = tiny_source(root, 3)?;

    // A missing --mcap folder fails before predicting, in one line.
    let pred = root.join("pred");
    let bad = root.join("nonexistent").join("dir").join("x.mcap");
    let line = fails_cleanly(&[
        "predict",
        "--checkpoint",
        s(&run),
        "--data",
        s(&data),
        "--out",
        s(&pred),
        "--mcap",
        s(&bad),
    ])?;
    assert!(line.contains("does not exist"), "{line}");
    assert!(!pred.exists(), "nothing predicted");

    // Synthetic frames have no stamp_ns: synthetic times 0, 100 ms, said on stderr.
    let mcap = root.join("pred.mcap");
    let args = [
        "predict",
        "--checkpoint",
        s(&run),
        "--data",
        s(&data),
        "--out",
        s(&pred),
        "--mcap",
        s(&mcap),
    ];
    let out = adacrop(&args)?;
    assert!(out.status.success(), "{out:?}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(stderr.matches("synthetic").count(), 1, "{stderr}");
    let json = read_json(&pred.join("predictions.json"))?;
    let images = json["images"].as_array().ok_or("images")?;
    let left: Vec<&serde_json::Value> = images.iter().filter(|p| p["side"] == "left").collect();
    assert_eq!(left.len(), 2);
    let topics = read_mcap(&mcap)?;
    assert_eq!(topics.len(), 2);
    for topic in ["/adacrop/annotations", "/adacrop/rows"] {
        let times: Vec<u64> = topics[topic].iter().map(|(t, _)| *t).collect();
        assert_eq!(times, vec![0, 100_000_000], "{topic}");
    }
    // The rows carry predictions.json's values, the annotations its keypoints.
    for ((_, row), p) in topics["/adacrop/rows"].iter().zip(&left) {
        assert_eq!(row["frame_id"], p["frame_id"]);
        assert_eq!(row["confidence"], p["confidence"]);
        assert_eq!(row["heading_deg"], p["heading_deg"]);
        assert_eq!(row["lateral_offset_m"], p["lateral_offset_m"]);
        assert_eq!(
            row["vanishing_point"]["x"],
            p["keypoints"]["vanishing_point"][0]
        );
    }
    let ann = &topics["/adacrop/annotations"][0].1;
    assert_eq!(
        ann["points"][0]["points"][1]["x"],
        left[0]["keypoints"]["left_intercept"][0]
    );
    assert_eq!(ann["points"][0]["points"].as_array().map(Vec::len), Some(3));

    // With stamps in dataset.json, the messages are logged at them.
    let mut dataset = read_json(&data.join("dataset.json"))?;
    let frames = dataset["frames"].as_array_mut().ok_or("frames")?;
    let mut stamps = BTreeMap::new();
    for (i, f) in frames.iter_mut().enumerate() {
        let stamp = 1_700_000_000_000_000_000_i64 + i as i64 * 66_000_000;
        stamps.insert(f["id"].as_str().ok_or("id")?.to_string(), stamp as u64);
        f["stamp_ns"] = stamp.into();
    }
    std::fs::write(
        data.join("dataset.json"),
        serde_json::to_string_pretty(&dataset)?,
    )?;
    let out = adacrop(&args)?;
    assert!(out.status.success(), "{out:?}");
    assert!(!String::from_utf8_lossy(&out.stderr).contains("synthetic"));
    let topics = read_mcap(&mcap)?;
    let rows = &topics["/adacrop/rows"];
    assert_eq!(rows.len(), 2);
    assert_eq!(topics["/adacrop/annotations"].len(), 2);
    for (t, row) in rows {
        assert_eq!(Some(t), stamps.get(row["frame_id"].as_str().ok_or("id")?));
    }
    let names: Vec<String> = std::fs::read_dir(root)?
        .map(|e| e.map(|e| e.file_name().to_string_lossy().into_owned()))
        .collect::<Result<_, _>>()?;
    assert!(!names.iter().any(|n| n.contains(".tmp-")), "{names:?}");
    Ok(())
}
