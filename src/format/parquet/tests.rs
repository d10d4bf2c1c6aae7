use super::*;

/// Decodes `bytes` expecting exactly the columns (names and types) of `like`.
fn decode_like(bytes: &[u8], like: &Table) -> Result<Table, String> {
    let columns: Vec<(&str, ColumnType)> = like
        .columns
        .iter()
        .map(|(n, c)| (n.as_str(), c.column_type()))
        .collect();
    decode(
        bytes,
        &Expected {
            columns: &columns,
            rows: None,
        },
    )
}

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
        let back = decode_like(&bytes, &table).unwrap();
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
    assert_eq!(decode_like(&bytes, &table).unwrap(), table);
}

#[test]
fn truncations_and_flips_are_errors_never_panics() {
    let table = sample(20);
    let bytes = encode(&table).unwrap();
    for cut in 0..bytes.len() {
        assert!(decode_like(&bytes[..cut], &table).is_err(), "cut at {cut}");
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
        if let Ok(t) = decode_like(&b, &table) {
            assert_eq!(encode(&t).unwrap(), b);
        }
    }
}

fn pairs_like(rows: usize) -> Table {
    Table {
        columns: vec![
            ("a".into(), Column::UInt32((0..rows as u32).collect())),
            (
                "m".into(),
                Column::Bool((0..rows).map(|i| i % 2 == 0).collect()),
            ),
        ],
    }
}

fn expect<'e>(columns: &'e [(&'e str, ColumnType)], rows: Option<u64>) -> Expected<'e> {
    Expected { columns, rows }
}

const PAIRS_LIKE: &[(&str, ColumnType)] = &[("a", ColumnType::UInt32), ("m", ColumnType::Bool)];

#[test]
fn appended_columns_are_checked_but_not_decoded() {
    let mut table = pairs_like(10);
    for k in 0..50 {
        table
            .columns
            .push((format!("null{k}"), Column::NullableUtf8(vec![None; 10])));
    }
    table.columns.push((
        "later".into(),
        Column::ListFloat64((0..10).map(|i| vec![i as f64; i % 3]).collect()),
    ));
    let bytes = encode(&table).unwrap();
    let back = decode(&bytes, &expect(PAIRS_LIKE, Some(10))).unwrap();
    assert_eq!(back, pairs_like(10), "only the kind's columns come back");
    // A page of an appended column that breaks the canonical form is refused although it is
    // not decoded: two runs of level 0 where the layout writes one maximal run.
    let split = [4u8, 0, 0, 0, 0x02, 0x00, 0x02, 0x00];
    let err = super::read::check_page(&split, ColumnType::NullableUtf8, 2, 2).unwrap_err();
    assert!(err.contains("two runs of level 0 in a row"), "{err}");
    let canonical = [2u8, 0, 0, 0, 0x04, 0x00];
    super::read::check_page(&canonical, ColumnType::NullableUtf8, 2, 2).unwrap();
    // Overlong varints, padding bits and trailing bytes.
    let overlong = [3u8, 0, 0, 0, 0x84, 0x00, 0x00];
    let err = super::read::check_page(&overlong, ColumnType::NullableUtf8, 2, 2).unwrap_err();
    assert!(err.contains("redundant zero group"), "{err}");
    let err = super::read::check_page(&[0b1000_0001], ColumnType::Bool, 3, 3).unwrap_err();
    assert!(err.contains("padding bits"), "{err}");
    let err = super::read::check_page(&[0, 0, 0, 0, 9], ColumnType::Utf8, 1, 1).unwrap_err();
    assert!(err.contains("after the utf8 values"), "{err}");
}

#[test]
fn the_footer_is_checked_before_any_page() {
    let table = pairs_like(4);
    let bytes = encode(&table).unwrap();
    // Rows other than the manifest's.
    let err = decode(&bytes, &expect(PAIRS_LIKE, Some(5))).unwrap_err();
    assert!(err.contains("num_rows 4, the manifest declares 5"), "{err}");
    // A missing, misplaced or retyped kind column.
    let swapped: &[(&str, ColumnType)] = &[("m", ColumnType::Bool), ("a", ColumnType::UInt32)];
    let err = decode(&bytes, &expect(swapped, None)).unwrap_err();
    assert!(err.contains("expected \"m\""), "{err}");
    let more: &[(&str, ColumnType)] = &[
        ("a", ColumnType::UInt32),
        ("m", ColumnType::Bool),
        ("z", ColumnType::Float32),
    ];
    let err = decode(&bytes, &expect(more, None)).unwrap_err();
    assert!(err.contains("missing column \"z\""), "{err}");
    let retyped: &[(&str, ColumnType)] = &[("a", ColumnType::Int32), ("m", ColumnType::Bool)];
    let err = decode(&bytes, &expect(retyped, None)).unwrap_err();
    assert!(err.contains("has type uint32, expected int32"), "{err}");
    // A second column of the same name, kind or appended.
    let mut twice = pairs_like(4);
    twice.columns.push(("a".into(), Column::UInt32(vec![0; 4])));
    let err = decode(&encode(&twice).unwrap(), &expect(PAIRS_LIKE, None)).unwrap_err();
    assert!(err.contains("a second column named \"a\""), "{err}");
    twice.columns[2].0 = "x".into();
    twice.columns.push(("x".into(), Column::UInt32(vec![0; 4])));
    let err = decode(&encode(&twice).unwrap(), &expect(PAIRS_LIKE, None)).unwrap_err();
    assert!(err.contains("a second column named \"x\""), "{err}");
}

/// Rewrites the footer of `bytes` with `edit` applied to its chunk layouts.
fn with_chunks(
    bytes: &[u8],
    columns: &[(&str, ColumnType)],
    rows: usize,
    edit: impl Fn(&mut Vec<super::write::ChunkLayout>),
) -> Vec<u8> {
    let footer = super::footer::read(bytes, &expect(columns, None)).unwrap();
    let mut chunks: Vec<super::write::ChunkLayout> = footer
        .chunks
        .iter()
        .map(|c| super::write::ChunkLayout {
            num_values: c.num_values,
            offset: c.offset,
            size: c.size,
        })
        .collect();
    edit(&mut chunks);
    let meta = super::write::file_metadata(columns, rows, &chunks);
    let data_end = footer.chunks.last().map_or(4, |c| c.offset + c.size);
    let mut out = bytes[..data_end].to_vec();
    out.extend_from_slice(&meta);
    out.extend_from_slice(&(meta.len() as u32).to_le_bytes());
    out.extend_from_slice(b"PAR1");
    out
}

#[test]
fn chunks_must_tile_the_file() {
    let table = Table {
        columns: vec![
            ("a".into(), Column::UInt32(vec![1, 2])),
            ("b".into(), Column::UInt32(vec![3, 4])),
        ],
    };
    let cols: &[(&str, ColumnType)] = &[("a", ColumnType::UInt32), ("b", ColumnType::UInt32)];
    let bytes = encode(&table).unwrap();
    assert_eq!(decode(&bytes, &expect(cols, Some(2))).unwrap(), table);
    // Both chunks point at the first page (same bytes, a valid page for either column).
    let shared = with_chunks(&bytes, cols, 2, |c| c[1] = c[0]);
    let err = decode(&shared, &expect(cols, Some(2))).unwrap_err();
    assert!(err.contains("chunks are contiguous"), "{err}");
    // A chunk that runs into the footer.
    let long = with_chunks(&bytes, cols, 2, |c| c[1].size += 1000);
    let err = decode(&long, &expect(cols, Some(2))).unwrap_err();
    assert!(err.contains("runs into the footer"), "{err}");
}

#[test]
fn row_groups_follow_the_row_count() {
    let bytes = encode(&pairs_like(3)).unwrap();
    // A footer claiming 2^20 + 1 rows needs two row groups; the file has one.
    let footer = super::footer::read(&bytes, &expect(PAIRS_LIKE, None)).unwrap();
    let chunks: Vec<super::write::ChunkLayout> = footer
        .chunks
        .iter()
        .map(|c| super::write::ChunkLayout {
            num_values: c.num_values,
            offset: c.offset,
            size: c.size,
        })
        .collect();
    let meta = super::write::file_metadata(PAIRS_LIKE, ROW_GROUP_ROWS + 1, &chunks);
    let data_end = footer.chunks.last().unwrap().offset + footer.chunks.last().unwrap().size;
    let mut forged = bytes[..data_end].to_vec();
    forged.extend_from_slice(&meta);
    forged.extend_from_slice(&(meta.len() as u32).to_le_bytes());
    forged.extend_from_slice(b"PAR1");
    let err = decode(&forged, &expect(PAIRS_LIKE, None)).unwrap_err();
    assert!(err.contains("row groups for"), "{err}");
}
