//! Tests of the frozen-encoder feature cache: fill/read round trip, counts, crash recovery
//! (stray temporaries, shards without index entries, missing shards), staleness across encoder
//! ids, f16 vs f32 storage and the dataset-level `ensure_dataset_features`.

use std::path::Path;

use adacrop_data::{Dataset, Frame, NoProgress, Split};
use adacrop_model::backend::default_device;
use adacrop_model::cache::{
    CacheDtype, CacheError, FeatureCache, FeatureKey, ImageSource, content_hash,
    default_cache_root, ensure_dataset_features,
};
use adacrop_model::encoder::Encoder;
use adacrop_model::encoder::builtin::BuiltinEncoder;
use image::{Rgb, RgbImage};

const SIZE: (usize, usize) = (28, 42);

fn test_image(seed: u32) -> RgbImage {
    RgbImage::from_fn(48, 32, |x, y| {
        let v = x
            .wrapping_mul(31)
            .wrapping_add(y.wrapping_mul(17))
            .wrapping_mul(seed + 3);
        Rgb([
            (v % 251) as u8,
            ((v / 7) % 253) as u8,
            ((x * 5 + seed * 40) % 256) as u8,
        ])
    })
}

fn items(n: u32, flips: bool) -> Vec<(FeatureKey, ImageSource)> {
    let mut out = Vec::new();
    for seed in 0..n {
        let img = test_image(seed);
        let hash = content_hash(img.as_raw());
        for flipped in [false, true] {
            if flipped && !flips {
                continue;
            }
            out.push((
                FeatureKey {
                    content_hash: hash.clone(),
                    flipped,
                },
                ImageSource::Image(img.clone()),
            ));
        }
    }
    out
}

fn read_all(cache: &FeatureCache, items: &[(FeatureKey, ImageSource)]) -> Vec<Vec<f32>> {
    items
        .iter()
        .map(|(k, _)| cache.read_values(k).expect("cached").0)
        .collect()
}

fn encoder() -> BuiltinEncoder {
    BuiltinEncoder::new(SIZE, &default_device())
}

#[test]
fn fill_computes_only_missing_entries_and_reads_back_the_encoder_output() -> Result<(), CacheError>
{
    let dir = tempfile::tempdir().map_err(|e| CacheError::Io {
        path: "tmp".into(),
        source: e,
    })?;
    let enc = encoder();
    let all = items(5, true);
    let cache = FeatureCache::open(dir.path(), &enc.id(), CacheDtype::F32)?;
    assert_eq!(cache.fill(&enc, &all[..4], 3, &NoProgress)?, 4);
    assert_eq!(cache.fill(&enc, &all, 3, &NoProgress)?, 6);
    assert_eq!(cache.fill(&enc, &all, 3, &NoProgress)?, 0);
    assert_eq!(cache.len(), 10);
    // f32 storage is bit-exact with a direct encoder call, flipped entries included.
    for (key, src) in &all[2..4] {
        let ImageSource::Image(img) = src else {
            unreachable!()
        };
        let input = adacrop_model::preprocess::image_to_input(img, SIZE, key.flipped)?;
        let direct = BuiltinEncoder::encode_planar(&input, 1, SIZE.0, SIZE.1)?;
        let (cached, shape) = cache.read_values(key)?;
        assert_eq!(shape, [384, 2, 3]);
        assert_eq!(cached, direct);
    }
    // The tensor API agrees with read_values, and batches keep the order of the keys.
    let keys: Vec<FeatureKey> = vec![all[3].0.clone(), all[0].0.clone()];
    let batch = cache.read_batch(&keys, &default_device())?;
    assert_eq!(batch.dims(), [2, 384, 2, 3]);
    let flat: Vec<f32> = batch
        .into_data()
        .try_into_vec_as::<f32>()
        .unwrap_or_default();
    assert_eq!(&flat[..384 * 6], &cache.read_values(&all[3].0)?.0[..]);
    let one = cache.read(&all[0].0, &default_device())?;
    assert_eq!(one.dims(), [384, 2, 3]);
    // A missing key is an error, not garbage.
    let absent = FeatureKey {
        content_hash: "0".repeat(64),
        flipped: false,
    };
    assert!(!cache.contains(&absent));
    assert!(matches!(
        cache.read_values(&absent),
        Err(CacheError::Missing { .. })
    ));
    Ok(())
}

#[test]
fn f16_storage_is_close_and_half_the_size() -> Result<(), CacheError> {
    let dir = tempfile::tempdir().map_err(|e| CacheError::Io {
        path: "tmp".into(),
        source: e,
    })?;
    let enc = encoder();
    let all = items(2, false);
    let c32 = FeatureCache::open(dir.path(), &enc.id(), CacheDtype::F32)?;
    let c16 = FeatureCache::open(dir.path(), &enc.id(), CacheDtype::F16)?;
    c32.fill(&enc, &all, 8, &NoProgress)?;
    c16.fill(&enc, &all, 8, &NoProgress)?;
    for (a, b) in read_all(&c32, &all).iter().zip(read_all(&c16, &all)) {
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() <= 1e-3 * (1.0 + x.abs()), "{x} vs {y}");
        }
    }
    let bytes = |c: &FeatureCache| c.index().entries.values().map(|e| e.nbytes).sum::<u64>();
    assert_eq!(bytes(&c32), 2 * bytes(&c16));
    Ok(())
}

fn shard_names(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    names.retain(|n| n.starts_with("shard-"));
    names.sort();
    names
}

#[test]
fn an_interrupted_run_resumes_and_equals_a_clean_run() -> Result<(), Box<dyn std::error::Error>> {
    let enc = encoder();
    let all = items(4, true);
    // Clean reference run.
    let clean_dir = tempfile::tempdir()?;
    let clean = FeatureCache::open(clean_dir.path(), &enc.id(), CacheDtype::F16)?;
    clean.fill(&enc, &all, 2, &NoProgress)?;
    let reference = read_all(&clean, &all);

    // A run "killed" at three different points.
    let dir = tempfile::tempdir()?;
    let cache = FeatureCache::open(dir.path(), &enc.id(), CacheDtype::F16)?;
    assert_eq!(cache.fill(&enc, &all[..6], 2, &NoProgress)?, 6);
    let fdir = cache.dir().to_path_buf();
    drop(cache);
    let shards = shard_names(&fdir);
    assert_eq!(shards.len(), 3);
    // (1) killed after writing shard 3 but before the index listed it;
    let index_path = fdir.join("index.json");
    let mut index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&index_path)?)?;
    if let Some(entries) = index["entries"].as_object_mut() {
        entries.retain(|_, e| e["shard"] != shards[2].as_str());
        assert_eq!(entries.len(), 4);
    }
    std::fs::write(&index_path, serde_json::to_string(&index)?)?;
    // (2) shard 2 lost (e.g. the disk copy was interrupted) while the index still lists it;
    std::fs::remove_file(fdir.join(&shards[1]))?;
    // (3) killed mid-write of the next shard an hour ago: a torn temporary file; and a
    // temporary of a write in progress in another process, which must be left alone.
    let torn = fdir.join(".shard-000004.safetensors.tmp-4242");
    std::fs::write(&torn, b"torn")?;
    let an_hour_ago = std::time::SystemTime::now() - std::time::Duration::from_secs(3600);
    std::fs::File::options()
        .write(true)
        .open(&torn)?
        .set_modified(an_hour_ago)?;
    let in_progress = fdir.join(".shard-000009.safetensors.tmp-4343");
    std::fs::write(&in_progress, b"being written")?;
    // A temporary dated in the future (clock skew) is a write in progress too.
    let skewed = fdir.join(".index.json.tmp-4444-0");
    std::fs::write(&skewed, b"{")?;
    let in_an_hour = std::time::SystemTime::now() + std::time::Duration::from_secs(3600);
    std::fs::File::options()
        .write(true)
        .open(&skewed)?
        .set_modified(in_an_hour)?;
    // A shard name a killed writer reserved an hour ago and never filled.
    let reserved = fdir.join("shard-000099.safetensors");
    std::fs::write(&reserved, b"")?;
    std::fs::File::options()
        .write(true)
        .open(&reserved)?
        .set_modified(an_hour_ago)?;

    let reopened = FeatureCache::open(dir.path(), &enc.id(), CacheDtype::F16)?;
    assert!(!torn.exists(), "stray temporary not removed");
    assert!(in_progress.exists(), "another writer's temporary removed");
    assert!(skewed.exists(), "a temporary dated in the future removed");
    assert!(!reserved.exists(), "an old, empty reserved shard kept");
    std::fs::remove_file(&in_progress)?;
    std::fs::remove_file(&skewed)?;
    // Shard 1 (listed) and shard 3 (adopted) survive; shard 2's entries are recomputed.
    assert_eq!(reopened.len(), 4);
    assert!(reopened.contains(&all[4].0) && reopened.contains(&all[5].0));
    assert!(!reopened.contains(&all[2].0) && !reopened.contains(&all[3].0));
    assert_eq!(reopened.fill(&enc, &all, 2, &NoProgress)?, 4);
    assert_eq!(read_all(&reopened, &all), reference);
    // And a further reopen sees a complete, consistent cache.
    let again = FeatureCache::open(dir.path(), &enc.id(), CacheDtype::F16)?;
    assert_eq!(again.fill(&enc, &all, 2, &NoProgress)?, 0);
    assert_eq!(read_all(&again, &all), reference);
    Ok(())
}

/// An index entry that points into a shard whose header holds another tensor there (what two
/// writers that once picked the same shard name could leave) is dropped on open, not served.
#[test]
fn an_entry_that_disagrees_with_its_shard_header_is_dropped()
-> Result<(), Box<dyn std::error::Error>> {
    let enc = encoder();
    let all = items(2, false);
    let dir = tempfile::tempdir()?;
    let cache = FeatureCache::open(dir.path(), &enc.id(), CacheDtype::F16)?;
    cache.fill(&enc, &all, 1, &NoProgress)?;
    let reference = read_all(&cache, &all);
    let fdir = cache.dir().to_path_buf();
    drop(cache);
    // Entry 0 now names entry 1's shard (same shape, so the same offset and length).
    let index_path = fdir.join("index.json");
    let mut index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&index_path)?)?;
    let name0 = format!("{}.orig", all[0].0.content_hash);
    let name1 = format!("{}.orig", all[1].0.content_hash);
    let shard1 = index["entries"][&name1]["shard"].clone();
    assert_ne!(index["entries"][&name0]["shard"], shard1);
    index["entries"][&name0]["shard"] = shard1;
    std::fs::write(&index_path, serde_json::to_string(&index)?)?;

    let reopened = FeatureCache::open(dir.path(), &enc.id(), CacheDtype::F16)?;
    // Dropped, then adopted back from its own shard (which the index no longer listed).
    assert_eq!(reopened.len(), 2);
    assert_eq!(read_all(&reopened, &all), reference);
    assert_eq!(reopened.fill(&enc, &all, 1, &NoProgress)?, 0);
    Ok(())
}

/// Two writers filling one folder at once (two processes, here two threads with a cache each)
/// never share a shard name: every entry reads back its own image's features.
#[test]
fn concurrent_writers_never_share_a_shard() -> Result<(), Box<dyn std::error::Error>> {
    let enc = encoder();
    let all = items(8, true);
    let clean_dir = tempfile::tempdir()?;
    let clean = FeatureCache::open(clean_dir.path(), &enc.id(), CacheDtype::F16)?;
    clean.fill(&enc, &all, 1, &NoProgress)?;
    let reference = read_all(&clean, &all);

    let dir = tempfile::tempdir()?;
    let (first, second) = all.split_at(all.len() / 2);
    std::thread::scope(|scope| -> Result<(), CacheError> {
        let writers: Vec<_> = [first, second]
            .into_iter()
            .map(|part| {
                let (enc, root) = (&enc, dir.path());
                scope.spawn(move || -> Result<usize, CacheError> {
                    let cache = FeatureCache::open(root, &enc.id(), CacheDtype::F16)?;
                    cache.fill(enc, part, 1, &NoProgress)
                })
            })
            .collect();
        for writer in writers {
            let computed = writer.join().expect("writer thread panicked")?;
            assert_eq!(computed, all.len() / 2);
        }
        Ok(())
    })?;
    let reopened = FeatureCache::open(dir.path(), &enc.id(), CacheDtype::F16)?;
    assert_eq!(reopened.len(), all.len());
    assert_eq!(shard_names(reopened.dir()).len(), all.len());
    assert_eq!(read_all(&reopened, &all), reference);
    Ok(())
}

/// The same features give the same shard bytes (no map-order dependence in the header).
#[test]
fn equal_shards_are_equal_bytes() -> Result<(), Box<dyn std::error::Error>> {
    let enc = encoder();
    let all = items(2, true);
    let mut shards = Vec::new();
    for _ in 0..2 {
        let dir = tempfile::tempdir()?;
        let cache = FeatureCache::open(dir.path(), &enc.id(), CacheDtype::F16)?;
        cache.fill(&enc, &all, 4, &NoProgress)?;
        let names = shard_names(cache.dir());
        assert_eq!(names.len(), 1);
        shards.push(std::fs::read(cache.dir().join(&names[0]))?);
    }
    assert_eq!(shards[0], shards[1]);
    Ok(())
}

#[test]
fn another_encoder_id_never_sees_stale_features() -> Result<(), Box<dyn std::error::Error>> {
    let dir = tempfile::tempdir()?;
    let enc = encoder();
    let all = items(2, false);
    let cache = FeatureCache::open(dir.path(), &enc.id(), CacheDtype::F16)?;
    cache.fill(&enc, &all, 4, &NoProgress)?;

    // Another input size: another folder, nothing cached.
    let other = BuiltinEncoder::new((42, 42), &default_device());
    let c2 = FeatureCache::open(dir.path(), &other.id(), CacheDtype::F16)?;
    assert!(c2.is_empty() && !c2.contains(&all[0].0));
    // Filling a cache with the wrong encoder is refused.
    assert!(matches!(
        c2.fill(&enc, &all, 4, &NoProgress),
        Err(CacheError::WrongEncoder { .. })
    ));

    // Two weights hashes that share the slug's 16-character prefix: the second is refused,
    // not served the first one's features.
    let mut one = enc.id();
    one.weights_hash = "0123456789abcdef-one".into();
    let mut two = one.clone();
    two.weights_hash = "0123456789abcdef-two".into();
    assert_eq!(one.slug(), two.slug());
    FeatureCache::open(dir.path(), &one, CacheDtype::F16)?;
    assert!(matches!(
        FeatureCache::open(dir.path(), &two, CacheDtype::F16),
        Err(CacheError::IdMismatch { .. })
    ));
    // An index of another format version is named as such, not as another encoder.
    let index_path = cache.dir().join("index.json");
    let text = std::fs::read_to_string(&index_path)?;
    std::fs::write(
        &index_path,
        text.replace("adacrop-feature-cache/1", "adacrop-feature-cache/2"),
    )?;
    assert!(matches!(
        FeatureCache::open(dir.path(), &enc.id(), CacheDtype::F16),
        Err(CacheError::WrongIndex { .. })
    ));
    // Another name: another folder.
    let mut named = enc.id();
    named.name = "dinov2-small".into();
    assert!(FeatureCache::open(dir.path(), &named, CacheDtype::F16)?.is_empty());
    Ok(())
}

#[test]
fn ensure_dataset_features_hashes_files_and_fills_left_right_and_flips()
-> Result<(), Box<dyn std::error::Error>> {
    let dir = tempfile::tempdir()?;
    let mut frames = Vec::new();
    for i in 0..3u32 {
        let left = format!("images/{i}-l.png");
        let right = format!("images/{i}-r.png");
        std::fs::create_dir_all(dir.path().join("images"))?;
        test_image(i).save(dir.path().join(&left))?;
        test_image(i + 10).save(dir.path().join(&right))?;
        frames.push(Frame {
            id: format!("f{i}"),
            left,
            right: if i == 2 { None } else { Some(right) },
            imu_roll_deg: None,
            split: Split::Train,
            keypoints: None,
            pose: None,
            stamp_ns: None,
        });
    }
    let enc = encoder();
    let first = ensure_dataset_features(dir.path(), &frames, &enc, true, &NoProgress)?;
    assert_eq!((first.computed, first.present), (10, 0));
    let key = first.key("f1", true, true).ok_or("no key")?;
    let expected_hash = content_hash(&std::fs::read(dir.path().join("images/1-r.png"))?);
    assert_eq!(key.content_hash, expected_hash);
    assert!(first.cache.contains(&key));
    assert!(first.key("f2", true, false).is_none());
    assert!(
        first
            .cache
            .dir()
            .starts_with(default_cache_root(dir.path()))
    );
    drop(first);
    let second = ensure_dataset_features(dir.path(), &frames, &enc, true, &NoProgress)?;
    assert_eq!((second.computed, second.present), (0, 10));
    // The index records the frames for readers that start from frame ids.
    assert_eq!(second.cache.index().frames.len(), 3);
    let _ = Dataset::image_path(dir.path(), "x");
    Ok(())
}

/// `fill` rewrites `index.json` at most every half minute and at the end: a fill that fails
/// part-way (here on an image file that does not exist) loses none of the shards it wrote, and
/// a complete fill leaves an index that lists every entry.
#[test]
fn a_fill_that_fails_part_way_keeps_its_shards() -> Result<(), Box<dyn std::error::Error>> {
    let enc = encoder();
    let all = items(3, true);
    let dir = tempfile::tempdir()?;
    let mut broken = all.clone();
    broken.push((
        FeatureKey {
            content_hash: "0".repeat(64),
            flipped: false,
        },
        ImageSource::Path(dir.path().join("missing.png")),
    ));
    let cache = FeatureCache::open(dir.path(), &enc.id(), CacheDtype::F16)?;
    assert!(cache.fill(&enc, &broken, 2, &NoProgress).is_err());
    let fdir = cache.dir().to_path_buf();
    drop(cache);
    assert_eq!(
        shard_names(&fdir).len(),
        3,
        "the three shards before the failure"
    );
    let reopened = FeatureCache::open(dir.path(), &enc.id(), CacheDtype::F16)?;
    assert_eq!(reopened.len(), 6, "every written entry adopted");
    assert_eq!(reopened.fill(&enc, &all, 2, &NoProgress)?, 0);

    let clean_dir = tempfile::tempdir()?;
    let clean = FeatureCache::open(clean_dir.path(), &enc.id(), CacheDtype::F16)?;
    assert_eq!(clean.fill(&enc, &all, 2, &NoProgress)?, 6);
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(clean.dir().join("index.json"))?)?;
    assert_eq!(index["entries"].as_object().map(|e| e.len()), Some(6));
    Ok(())
}
