//! Shared helper of the synthetic generator's spatial grids (pores, face bumps).

/// Flattens per-cell lists into CSR form: cell `c` owns `items[start[c] .. start[c + 1]]`.
pub(crate) fn flatten<T>(cells: Vec<Vec<T>>) -> (Vec<u32>, Vec<T>) {
    let mut start = Vec::with_capacity(cells.len() + 1);
    let mut items = Vec::with_capacity(cells.iter().map(Vec::len).sum());
    start.push(0u32);
    for cell in cells {
        items.extend(cell);
        start.push(items.len() as u32);
    }
    (start, items)
}

#[cfg(test)]
mod tests {
    #[test]
    fn flatten_keeps_cell_boundaries() {
        let (start, items) = super::flatten(vec![vec![1, 2], vec![], vec![3]]);
        assert_eq!(start, vec![0, 2, 2, 3]);
        assert_eq!(items, vec![1, 2, 3]);
    }
}
