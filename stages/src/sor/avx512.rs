//! The per-point candidate selection of `leaf_means` with AVX-512 (runtime-detected): f32
//! distances to 16 candidates per instruction, the passing ones compressed into place, and
//! up to 32 of them sorted by a bitonic network in two vector registers. It returns exactly
//! what the portable `collect_sorted` returns (the tests compare the two), only faster: no
//! branch per candidate, none per comparison.

use std::arch::x86_64::*;

/// Most keys the network sorts; more and the caller takes the portable path.
pub(super) const MAX_KEYS: usize = 32;

/// Whether this CPU can run [`collect_sorted`].
pub(super) fn available() -> bool {
    is_x86_feature_detected!("avx512f")
}

/// Lanes that take the larger of a pair in the bitonic step with block `k` and distance `j`
/// (ascending blocks where `lane & k == 0`).
const fn max_lanes(k: usize, j: usize) -> u16 {
    let mut mask = 0u16;
    let mut lane = 0;
    while lane < 16 {
        if ((lane & j) != 0) != ((lane & k) != 0) {
            mask |= 1 << lane;
        }
        lane += 1;
    }
    mask
}

/// The lane numbers 0..16.
#[inline]
#[target_feature(enable = "avx512f")]
fn lane_numbers() -> __m512i {
    _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15)
}

/// The mask of the first `count` lanes (all 16 for 16 or more).
fn first_lanes(count: usize) -> u16 {
    if count >= 16 {
        u16::MAX
    } else {
        (1 << count) - 1
    }
}

/// `p` in every lane, one vector per axis.
#[inline]
#[target_feature(enable = "avx512f")]
fn broadcast(p: &[f32; 3]) -> [__m512; 3] {
    [
        _mm512_set1_ps(p[0]),
        _mm512_set1_ps(p[1]),
        _mm512_set1_ps(p[2]),
    ]
}

/// One compare-exchange step: each lane meets lane `^ j`; `max` lanes keep the larger.
#[inline]
#[target_feature(enable = "avx512f")]
fn step(v: __m512i, j: i32, max: u16) -> __m512i {
    let partner =
        _mm512_permutexvar_epi32(_mm512_xor_si512(lane_numbers(), _mm512_set1_epi32(j)), v);
    let low = _mm512_min_epi32(v, partner);
    let high = _mm512_max_epi32(v, partner);
    _mm512_mask_blend_epi32(max, low, high)
}

/// Sorts 16 keys ascending.
#[inline]
#[target_feature(enable = "avx512f")]
fn sort16(mut v: __m512i) -> __m512i {
    v = step(v, 1, max_lanes(2, 1));
    v = step(v, 2, max_lanes(4, 2));
    v = step(v, 1, max_lanes(4, 1));
    v = step(v, 4, max_lanes(8, 4));
    v = step(v, 2, max_lanes(8, 2));
    v = step(v, 1, max_lanes(8, 1));
    merge16(v)
}

/// Sorts 16 keys that form a bitonic sequence ascending.
#[inline]
#[target_feature(enable = "avx512f")]
fn merge16(mut v: __m512i) -> __m512i {
    v = step(v, 8, max_lanes(16, 8));
    v = step(v, 4, max_lanes(16, 4));
    v = step(v, 2, max_lanes(16, 2));
    step(v, 1, max_lanes(16, 1))
}

/// f32 squared distances from `p` to the 16 candidates of `x, y, z` from `start` (fewer at the
/// end: the lanes past it are masked off), computed as the portable code does; and the mask of
/// the lanes that exist.
///
/// # Safety
/// `start < x.len()`, and `y`, `z` at least as long as `x`.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn distances16(p: [__m512; 3], [x, y, z]: [&[f32]; 3], start: usize) -> (__m512, u16) {
    let lanes = first_lanes(x.len() - start);
    // SAFETY: the masked loads read only the lanes within the slices.
    let (cx, cy, cz) = unsafe {
        (
            _mm512_maskz_loadu_ps(lanes, x.as_ptr().add(start)),
            _mm512_maskz_loadu_ps(lanes, y.as_ptr().add(start)),
            _mm512_maskz_loadu_ps(lanes, z.as_ptr().add(start)),
        )
    };
    let (dx, dy, dz) = (
        _mm512_sub_ps(p[0], cx),
        _mm512_sub_ps(p[1], cy),
        _mm512_sub_ps(p[2], cz),
    );
    // The portable path's expression and order: (dx dx + dy dy) + dz dz, no fused ops.
    let d2 = _mm512_add_ps(
        _mm512_add_ps(_mm512_mul_ps(dx, dx), _mm512_mul_ps(dy, dy)),
        _mm512_mul_ps(dz, dz),
    );
    (d2, lanes)
}

/// Appends to `found` (f32 squared distance bits, item) of the points `x, y, z` (with their
/// `items`) within `bound2` of `p`, in order: what `coarse_distances` then `for_each_within`
/// give.
///
/// # Safety
/// The CPU must have AVX-512F ([`available`]).
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn append_within(
    p: &[f32; 3],
    [x, y, z]: [&[f32]; 3],
    items: &[u32],
    bound2: f32,
    found: &mut Vec<(u32, u32)>,
) {
    assert!(y.len() == x.len() && z.len() == x.len() && items.len() == x.len());
    let centre = broadcast(p);
    let limit = _mm512_set1_ps(bound2);
    let mut start = 0;
    while start < x.len() {
        // SAFETY: start < x.len(), the slices are as long.
        let (d2, lanes) = unsafe { distances16(centre, [x, y, z], start) };
        let within = _mm512_cmp_ps_mask::<_CMP_LE_OQ>(d2, limit) & lanes;
        if within != 0 {
            let mut bits = [0i32; 16];
            // SAFETY: 16 lanes into an array of 16.
            unsafe {
                _mm512_storeu_epi32(
                    bits.as_mut_ptr(),
                    _mm512_maskz_compress_epi32(within, _mm512_castps_si512(d2)),
                )
            };
            let mut mask = within;
            for &b in &bits[..within.count_ones() as usize] {
                let lane = mask.trailing_zeros() as usize;
                mask &= mask - 1;
                found.push((b as u32, items[start + lane]));
            }
        }
        start += 16;
    }
}

/// Keys within `bound2` (f32 squared distance bits and index, as `collect_sorted` makes them)
/// of `p` among the candidates `x, y, z`, sorted by their order bits, into `passing`; `false`
/// (and `passing` unspecified) when more than [`MAX_KEYS`] pass.
///
/// # Safety
/// The CPU must have AVX-512F ([`available`]).
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn collect_sorted(
    p: &[f32; 3],
    [x, y, z]: [&[f32]; 3],
    bound2: f32,
    passing: &mut Vec<u64>,
) -> bool {
    let len = x.len();
    assert!(y.len() == len && z.len() == len);
    // Room for a whole vector past the last kept key.
    let mut bits = [0i32; MAX_KEYS + 16];
    let mut index = [0i32; MAX_KEYS + 16];
    let mut kept = 0usize;
    let centre = broadcast(p);
    let limit = _mm512_set1_ps(bound2);
    let lanes = lane_numbers();
    let mut start = 0;
    while start < len {
        // SAFETY: start < len, the slices are as long.
        let (d2, tail) = unsafe { distances16(centre, [x, y, z], start) };
        let within = _mm512_cmp_ps_mask::<_CMP_LE_OQ>(d2, limit) & tail;
        let n = within.count_ones() as usize;
        if kept + n > MAX_KEYS {
            return false;
        }
        let packed_bits = _mm512_maskz_compress_epi32(within, _mm512_castps_si512(d2));
        let packed_index = _mm512_maskz_compress_epi32(
            within,
            _mm512_add_epi32(lanes, _mm512_set1_epi32(start as i32)),
        );
        // SAFETY: kept <= MAX_KEYS, so 16 lanes from `kept` fit in the arrays.
        unsafe {
            _mm512_storeu_epi32(bits.as_mut_ptr().add(kept), packed_bits);
            _mm512_storeu_epi32(index.as_mut_ptr().add(kept), packed_index);
        }
        kept += n;
        start += 16;
    }
    // Sort keys: the order bits, then the position among the kept (distinct); i32::MAX pads.
    let order_mask = _mm512_set1_epi32(!super::ORDER_LOW_MASK as i32);
    let key = |from: usize| {
        // SAFETY: `from + 16 <= MAX_KEYS + 16`.
        let b = unsafe { _mm512_loadu_epi32(bits.as_ptr().add(from)) };
        let position = _mm512_add_epi32(lanes, _mm512_set1_epi32(from as i32));
        _mm512_mask_mov_epi32(
            _mm512_set1_epi32(i32::MAX),
            first_lanes(kept.saturating_sub(from)),
            _mm512_or_si512(_mm512_and_si512(b, order_mask), position),
        )
    };
    let mut sorted = [0i32; MAX_KEYS];
    if kept <= 16 {
        let low = sort16(key(0));
        // SAFETY: 16 lanes into an array of 32.
        unsafe { _mm512_storeu_epi32(sorted.as_mut_ptr(), low) };
    } else {
        let reverse = _mm512_setr_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
        let first = sort16(key(0));
        let second = _mm512_permutexvar_epi32(reverse, sort16(key(16)));
        // first ++ reversed second is bitonic: the half-cleaner puts the lower 16 first.
        let low = merge16(_mm512_min_epi32(first, second));
        let high = merge16(_mm512_max_epi32(first, second));
        // SAFETY: 2 x 16 lanes into an array of 32.
        unsafe {
            _mm512_storeu_epi32(sorted.as_mut_ptr(), low);
            _mm512_storeu_epi32(sorted.as_mut_ptr().add(16), high);
        }
    }
    passing.clear();
    passing.extend(sorted[..kept].iter().map(|&key| {
        let at = (key as u32 & super::ORDER_LOW_MASK) as usize;
        super::candidate_key(bits[at] as u32, index[at] as usize)
    }));
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::num::NonZeroUsize;

    /// Candidates, a point and a bound, with coordinates on a coarse grid so that many
    /// candidates are at equal distances (a seeded linear congruential generator).
    struct TiedCases(u64);

    struct Case {
        x: Vec<f32>,
        y: Vec<f32>,
        z: Vec<f32>,
        p: [f32; 3],
        bound2: f32,
    }

    impl TiedCases {
        fn unit(&mut self) -> f32 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 40) as f32 / (1u64 << 24) as f32
        }

        fn next(&mut self, len: usize) -> Case {
            let mut axis = || {
                (0..len)
                    .map(|_| (self.unit() * 8.0).round() * 0.25)
                    .collect::<Vec<f32>>()
            };
            let (x, y, z) = (axis(), axis(), axis());
            let p = [self.unit() * 2.0, self.unit() * 2.0, self.unit() * 2.0];
            Case {
                x,
                y,
                z,
                p,
                bound2: self.unit() * 6.0,
            }
        }
    }

    /// Whether the comparisons can run here (they are skipped, saying so, where not).
    fn can_compare() -> bool {
        if !available() {
            eprintln!("no AVX-512 on this CPU: nothing to compare");
        }
        available()
    }

    /// The portable path's f32 squared distances from the case's point to its candidates.
    fn portable_coarse(case: &Case, coarse: &mut Vec<f32>) {
        coarse.clear();
        let candidates = [case.x.clone(), case.y.clone(), case.z.clone()];
        super::super::coarse_distances(&case.p, &candidates, coarse);
    }

    #[test]
    fn cuts_the_same_candidates_as_the_portable_code() {
        if !can_compare() {
            return;
        }
        let mut cases = TiedCases(5);
        let (mut coarse, mut want, mut got) = (vec![], vec![], vec![]);
        for case in 0..500 {
            let len = case % 300;
            let case_data = cases.next(len);
            portable_coarse(&case_data, &mut coarse);
            let Case { x, y, z, p, bound2 } = case_data;
            let items: Vec<u32> = (0..len as u32).map(|i| i * 7 + 3).collect();
            want.clear();
            super::super::for_each_within(&coarse, bound2, |j, d2| {
                want.push((d2.to_bits(), items[j]))
            });
            got.clear();
            // SAFETY: checked above.
            unsafe { append_within(&p, [&x, &y, &z], &items, bound2, &mut got) };
            assert_eq!(got, want, "case {case}");
        }
    }

    #[test]
    fn equals_the_portable_selection() {
        if !can_compare() {
            return;
        }
        let mut cases = TiedCases(11);
        let (mut portable, mut sorted, mut coarse) = (vec![], vec![], vec![]);
        let mut fast = vec![];
        let mut compared = [0usize; 3];
        for case in 0..3000 {
            // Up to 64, where the portable code keeps every passing candidate.
            let case_data = cases.next(1 + case % 64);
            portable_coarse(&case_data, &mut coarse);
            let Case { x, y, z, p, bound2 } = case_data;
            let query_len = NonZeroUsize::new(1).unwrap();
            super::super::collect_sorted(&coarse, bound2, query_len, &mut portable, &mut sorted);
            // SAFETY: checked above.
            let done = unsafe { collect_sorted(&p, [&x, &y, &z], bound2, &mut fast) };
            assert_eq!(
                done,
                portable.len() <= MAX_KEYS,
                "case {case}: {} candidates, portable {} fast {}",
                x.len(),
                portable.len(),
                fast.len()
            );
            if done {
                assert_eq!(fast, portable, "case {case}");
                compared[usize::from(!portable.is_empty()) + usize::from(portable.len() > 16)] += 1;
            }
        }
        // Empty, up to 16 and 17 to 32 kept were all compared.
        assert!(compared.iter().all(|&n| n > 100), "{compared:?}");
    }
}
