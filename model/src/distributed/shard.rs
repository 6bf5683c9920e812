//! A rank's share of a global batch: the whole batch (samples, noise, times) is drawn the same way
//! on every rank from the step's seed, and rank r keeps the samples `i` with `i % world == r`, so
//! the shares together are exactly the single-process batch.

/// The batch rows of `rank` among `world` ranks, for a batch of `n`.
pub fn rows_of(n: usize, world: usize, rank: usize) -> Vec<usize> {
    (0..n).filter(|i| i % world.max(1) == rank).collect()
}

/// The `per`-value rows `rows` of `values` (row-major), in that order.
pub fn select<T: Copy>(values: &[T], per: usize, rows: &[usize]) -> Vec<T> {
    let mut out = Vec::with_capacity(rows.len() * per);
    for &r in rows {
        out.extend_from_slice(&values[r * per..(r + 1) * per]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shares_cover_the_batch_once() {
        let n = 7;
        let mut all: Vec<usize> = (0..3).flat_map(|r| rows_of(n, 3, r)).collect();
        all.sort_unstable();
        assert_eq!(all, (0..n).collect::<Vec<_>>());
        assert_eq!(rows_of(2, 3, 2), Vec::<usize>::new());
        assert_eq!(select(&[1, 2, 3, 4, 5, 6], 2, &[2, 0]), vec![5, 6, 1, 2]);
    }
}
