//! `Residency::Memory`: shards read into memory on first use, immune to later changes of the
//! file, and (with `verify_shards`) hash-checked on the very bytes served.

mod common;

use common::{expected, hand_made, temp_store, write_ref};
use porepatch::{Dataset, Encoding, Error, OpenOptions, PairSource, Residency};

#[test]
fn memory_residency_serves_the_same_patches_as_the_map() {
    for encoding in [Encoding::Raw, Encoding::Zstd] {
        let (_dir, store) = temp_store(encoding);
        write_ref(&store, "main", &hand_made(), PairSource::None);
        let e = expected(&hand_made());
        let memory = OpenOptions::default().residency(Residency::Memory);
        let ds = Dataset::open_with(&store, "main", memory.verify_shards(true)).unwrap();
        assert_eq!(ds.len(), e.len());
        for i in 0..ds.len() {
            assert_eq!(
                &ds.patch(i).unwrap()[..],
                e.patch(i),
                "{encoding:?} patch {i}"
            );
            assert_eq!(ds.meta(i).unwrap(), e.metas[i]);
        }
    }
}

#[test]
fn a_shard_truncated_after_it_was_read_does_not_reach_the_data() {
    let (_dir, store) = temp_store(Encoding::Raw);
    write_ref(&store, "main", &hand_made(), PairSource::None);
    let e = expected(&hand_made());
    let options = OpenOptions::default().residency(Residency::Memory);
    let ds = Dataset::open_with(&store, "main", options).unwrap();
    // Touch every shard, then let "another tool" truncate every object file in place.
    let before: Vec<Vec<u8>> = (0..ds.len())
        .map(|i| ds.patch(i).unwrap().to_vec())
        .collect();
    for shard in &ds.manifest().shards {
        let file = std::fs::OpenOptions::new()
            .write(true)
            .open(store.object_path(&shard.id))
            .unwrap();
        file.set_len(10).unwrap();
    }
    for (i, patch) in before.iter().enumerate() {
        assert_eq!(&ds.patch(i).unwrap()[..], &patch[..]);
        assert_eq!(&patch[..], e.patch(i));
    }
    // A fresh open sees the damage as an error, never as data.
    let again = Dataset::open_with(&store, "main", options).unwrap();
    assert!(matches!(again.patch(0), Err(Error::SizeMismatch { .. })));
}

#[test]
fn memory_residency_with_verify_hashes_the_bytes_it_serves() {
    let (_dir, store) = temp_store(Encoding::Raw);
    write_ref(&store, "main", &hand_made(), PairSource::None);
    let shard = {
        let ds = Dataset::open(&store, "main").unwrap();
        ds.manifest().shards[0].clone()
    };
    // Flip one pixel byte: same size, same structure, different hash.
    let path = store.object_path(&shard.id);
    let mut bytes = std::fs::read(&path).unwrap();
    let at = bytes.len() / 2;
    bytes[at] ^= 0xff;
    std::fs::write(&path, &bytes).unwrap();
    let options = OpenOptions::default()
        .residency(Residency::Memory)
        .verify_shards(true);
    let ds = Dataset::open_with(&store, "main", options).unwrap();
    match ds.patch(0) {
        Err(Error::HashMismatch { id, kind, .. }) => {
            assert_eq!(id, shard.id.to_hex());
            assert_eq!(kind, "shard");
        }
        other => panic!("{other:?}"),
    }
}
