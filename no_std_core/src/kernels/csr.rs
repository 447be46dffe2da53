//! Destination-sorted compressed sparse rows from an edge list.
//!
//! Edges are ordered by destination, ties by source, remaining ties (duplicate edges) by their input position: two
//! stable counting sorts (by source, then by destination), O(E + N), no comparisons, so the order is a pure function
//! of the edge list. Output: `rowptr[n_dst + 1]` (edges of destination `i` are `rowptr[i]..rowptr[i + 1]`) and
//! `perm[E]` (input index of each sorted edge).
//!
//! Scratch: [`csr_scratch`] `u32`s.

/// `u32` scratch [`build_csr`] needs.
pub fn csr_scratch(n_src: usize, n_dst: usize, n_edges: usize) -> usize {
    n_src.max(n_dst) + 1 + n_edges
}

/// Builds the CSR of `(src, dst)` edges.
///
/// # Panics
/// If the slices disagree in length, `rowptr` is not `n_dst + 1` long, scratch is short, or an index is out of
/// range (callers validate data first; out-of-range here is a programming error).
#[track_caller]
pub fn build_csr(
    rowptr: &mut [u32],
    perm: &mut [u32],
    src: &[u32],
    dst: &[u32],
    n_src: usize,
    n_dst: usize,
    scratch: &mut [u32],
) {
    let e = src.len();
    assert!(
        dst.len() == e && perm.len() == e && rowptr.len() == n_dst + 1,
        "build_csr: shapes"
    );
    assert!(
        scratch.len() >= csr_scratch(n_src, n_dst, e),
        "build_csr: scratch too short"
    );
    let (count, rest) = scratch.split_at_mut(n_src.max(n_dst) + 1);
    let by_src = &mut rest[..e];
    // Pass 1: stable counting sort by source.
    count[..n_src + 1].iter_mut().for_each(|c| *c = 0);
    for &s in src {
        assert!(
            (s as usize) < n_src,
            "build_csr: source {s} out of range {n_src}"
        );
        count[s as usize + 1] += 1;
    }
    for i in 0..n_src {
        count[i + 1] += count[i];
    }
    for (idx, &s) in src.iter().enumerate() {
        let slot = &mut count[s as usize];
        by_src[*slot as usize] = idx as u32;
        *slot += 1;
    }
    // Pass 2: stable counting sort of that order by destination.
    rowptr.iter_mut().for_each(|c| *c = 0);
    for &d in dst {
        assert!(
            (d as usize) < n_dst,
            "build_csr: destination {d} out of range {n_dst}"
        );
        rowptr[d as usize + 1] += 1;
    }
    for i in 0..n_dst {
        rowptr[i + 1] += rowptr[i];
    }
    count[..n_dst].copy_from_slice(&rowptr[..n_dst]);
    for &idx in by_src.iter() {
        let d = dst[idx as usize] as usize;
        perm[count[d] as usize] = idx;
        count[d] += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::testutil::Rng;
    use std::vec;
    use std::vec::Vec;

    #[test]
    fn sorted_by_destination_then_source_then_position() {
        let mut rng = Rng::new(11);
        for &(n_src, n_dst, e) in &[
            (0usize, 0usize, 0usize),
            (1, 1, 0),
            (7, 3, 17),
            (17, 17, 129),
            (3, 129, 7),
            (2, 1, 50),
        ] {
            let (src, dst): (Vec<u32>, Vec<u32>) = if n_src == 0 || n_dst == 0 {
                (vec![], vec![])
            } else {
                (0..e)
                    .map(|_| (rng.below(n_src) as u32, rng.below(n_dst) as u32))
                    .unzip()
            };
            let mut rowptr = vec![0u32; n_dst + 1];
            let mut perm = vec![0u32; src.len()];
            let mut scratch = vec![0u32; csr_scratch(n_src, n_dst, src.len())];
            build_csr(
                &mut rowptr,
                &mut perm,
                &src,
                &dst,
                n_src,
                n_dst,
                &mut scratch,
            );
            let mut want: Vec<u32> = (0..src.len() as u32).collect();
            want.sort_by_key(|&i| (dst[i as usize], src[i as usize], i));
            assert_eq!(perm, want);
            for i in 0..n_dst {
                for p in rowptr[i]..rowptr[i + 1] {
                    assert_eq!(dst[perm[p as usize] as usize] as usize, i);
                }
            }
            assert_eq!(rowptr[n_dst] as usize, src.len());
        }
    }
}
