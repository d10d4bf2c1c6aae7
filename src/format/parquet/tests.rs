use super::*;

fn sample(rows: usize) -> Table {
    let s = |i: usize| format!("s{}", i % 7);
    Table {
        columns: vec![
            ("id".into(), Column::Utf8((0..rows).map(s).collect())),
            (
                "reason".into(),
                Column::NullableUtf8((0..rows).map(|i| (i % 3 == 0).then(|| s(i))).collect()),
            ),
            (
                "ok".into(),
                Column::Bool((0..rows).map(|i| i % 5 < 2).collect()),
            ),
            (
                "r".into(),
                Column::UInt8((0..rows).map(|i| i as u8).collect()),
            ),
            (
                "a".into(),
                Column::UInt32((0..rows).map(|i| i as u32 * 3).collect()),
            ),
            (
                "m".into(),
                Column::Int32((0..rows).map(|i| -(i as i32)).collect()),
            ),
            (
                "w".into(),
                Column::UInt64((0..rows).map(|i| u64::MAX - i as u64).collect()),
            ),
            (
                "f".into(),
                Column::Float32((0..rows).map(|i| i as f32 / 3.0).collect()),
            ),
            (
                "d".into(),
                Column::Float64((0..rows).map(|i| i as f64 * 1e300).collect()),
            ),
            (
                "params".into(),
                Column::ListFloat64(
                    (0..rows)
                        .map(|i| (0..i % 4).map(|k| k as f64).collect())
                        .collect(),
                ),
            ),
        ],
    }
}

#[test]
fn round_trips_and_is_deterministic() {
    for rows in [0, 1, 2, 9, 100] {
        let table = sample(rows);
        let bytes = encode(&table).unwrap();
        assert_eq!(bytes, encode(&table.clone()).unwrap());
        let back = decode(&bytes).unwrap();
        assert_eq!(back, table, "rows {rows}");
    }
}

#[test]
fn several_row_groups() {
    let rows = ROW_GROUP_ROWS + 3;
    let table = Table {
        columns: vec![("a".into(), Column::UInt32((0..rows as u32).collect()))],
    };
    let bytes = encode(&table).unwrap();
    assert_eq!(decode(&bytes).unwrap(), table);
}

#[test]
fn truncations_and_flips_are_errors_never_panics() {
    let bytes = encode(&sample(20)).unwrap();
    for cut in 0..bytes.len() {
        assert!(decode(&bytes[..cut]).is_err(), "cut at {cut}");
    }
    let mut state = 7u64;
    for _ in 0..4000 {
        let mut b = bytes.clone();
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let at = (state >> 33) as usize % b.len();
        b[at] ^= 1 << ((state >> 20) % 8);
        // Either rejected, or (a flip inside a value) decoded to the same-shaped table.
        if let Ok(t) = decode(&b) {
            assert_eq!(encode(&t).unwrap(), b);
        }
    }
}

#[test]
fn tmp_dump_for_pyarrow() {
    std::fs::write("/tmp/sample.parquet", encode(&sample(9)).unwrap()).unwrap();
    std::fs::write("/tmp/empty.parquet", encode(&sample(0)).unwrap()).unwrap();
}
