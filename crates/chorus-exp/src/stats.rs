//! Small statistics helpers used to aggregate several runs of an experiment.
//!
//! Conventions shared by every function here:
//!
//! * **NaN means "missing"**: NaN entries are skipped (like numpy's `nanmean`, `nanstd`,
//!   `nanquantile`), so a run that has not logged a value yet does not poison an aggregate.
//!   Infinities are *not* skipped.
//! * An aggregate over no (non-NaN) value is NaN, except [`std()`], which is `0.0` for fewer
//!   than two values.
//! * [`std()`] is the **sample** standard deviation (divides by `n - 1`, numpy's `ddof=1`).

/// The non-NaN values of `xs`, in order.
fn present(xs: &[f64]) -> impl Iterator<Item = f64> + '_ {
    xs.iter().copied().filter(|x| !x.is_nan())
}

/// Arithmetic mean of the non-NaN values of `xs`; NaN when there is none.
pub fn mean(xs: &[f64]) -> f64 {
    let (sum, n) = present(xs).fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 {
        f64::NAN
    } else {
        sum / n as f64
    }
}

/// Sample standard deviation (divides by `n - 1`, numpy's `ddof=1`) of the non-NaN values of
/// `xs`; `0.0` when fewer than two values are present.
pub fn std(xs: &[f64]) -> f64 {
    mean_std(xs).1
}

/// `(mean(xs), std(xs))`: see [`mean`] and [`std()`].
pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    let m = mean(xs);
    let n = present(xs).count();
    if n < 2 {
        return (m, 0.0);
    }
    let ss: f64 = present(xs).map(|x| (x - m) * (x - m)).sum();
    (m, (ss / (n - 1) as f64).sqrt())
}

/// Median of the non-NaN values of `xs` (the mean of the two middle values for an even
/// count); NaN when there is none. Same as `quantile(xs, 0.5)`.
pub fn median(xs: &[f64]) -> f64 {
    quantile(xs, 0.5)
}

/// The `q`-quantile (`0 <= q <= 1`) of the non-NaN values of `xs`, by linear interpolation
/// between the closest ranks, as numpy's default `np.quantile(xs, q)` (method `"linear"`):
/// with the values sorted as `s[0..n]`, `h = (n - 1) q` and the result
/// `s[floor(h)] + (h - floor(h)) (s[floor(h) + 1] - s[floor(h)])`.
///
/// NaN when no value is present or when `q` is NaN or outside `[0, 1]`.
pub fn quantile(xs: &[f64], q: f64) -> f64 {
    if !(0.0..=1.0).contains(&q) {
        return f64::NAN;
    }
    let mut s: Vec<f64> = present(xs).collect();
    if s.is_empty() {
        return f64::NAN;
    }
    s.sort_by(f64::total_cmp);
    let h = (s.len() - 1) as f64 * q;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(s.len() - 1);
    s[lo] + (h - lo as f64) * (s[hi] - s[lo])
}

/// Aligns several runs' `(x, y)` series onto the common x `grid`.
///
/// Returns one vector per run (outer index = run, in the order of `runs`), each with one
/// value per grid point: the `y` of the run's last point whose `x` is at or before that grid
/// point (the value "in force" there, as for a step function), or NaN where the run has no
/// point yet. Points need not be sorted (they are sorted by `x`, stably, so of several points
/// at the same `x` the later one wins); points with a NaN `x` are ignored. The grid need not
/// be sorted either.
pub fn align_last(runs: &[Vec<(f64, f64)>], grid: &[f64]) -> Vec<Vec<f64>> {
    runs.iter()
        .map(|run| {
            let mut pts: Vec<(f64, f64)> =
                run.iter().copied().filter(|(x, _)| !x.is_nan()).collect();
            pts.sort_by(|a, b| a.0.total_cmp(&b.0));
            grid.iter()
                .map(|&g| {
                    // Number of points with x <= g; the last of them is in force at g.
                    let k = pts.partition_point(|&(x, _)| x <= g);
                    if k == 0 {
                        f64::NAN
                    } else {
                        pts[k - 1].1
                    }
                })
                .collect()
        })
        .collect()
}

/// Per-grid-point mean and sample standard deviation over aligned runs (as produced by
/// [`align_last`]: outer index = run, inner index = grid point), ignoring NaN entries.
///
/// Returns `(means, stds)`, each as long as the longest run (a shorter run counts as missing
/// past its end). A point that no run has is NaN in `means` and `0.0` in `stds`; a point that
/// one run has has that run's value and a `0.0` std (see [`mean_std`]).
pub fn band(runs_aligned: &[Vec<f64>]) -> (Vec<f64>, Vec<f64>) {
    let len = runs_aligned.iter().map(Vec::len).max().unwrap_or(0);
    let mut column = Vec::with_capacity(runs_aligned.len());
    (0..len)
        .map(|i| {
            column.clear();
            column.extend(runs_aligned.iter().filter_map(|r| r.get(i).copied()));
            mean_std(&column)
        })
        .unzip()
}

/// Trailing (causal) moving average with a window of `window` points: element `i` of the
/// result is the mean of the non-NaN values among `xs[i + 1 - window ..= i]` (fewer at the
/// start, where the window is partial), NaN when all of them are NaN. The result is as long
/// as `xs`; a `window` of 0 is treated as 1 (the input, unchanged).
pub fn moving_average(xs: &[f64], window: usize) -> Vec<f64> {
    let w = window.max(1);
    (0..xs.len())
        .map(|i| mean(&xs[(i + 1).saturating_sub(w)..=i]))
        .collect()
}

/// Median of `xs` (NaN ignored) with a 95% percentile-bootstrap confidence interval
/// (`resamples` resamples with replacement from a fixed seed, so reports are reproducible):
/// `(median, low, high)`; all NaN for no value, the value itself for one.
pub fn median_ci95(xs: &[f64], resamples: usize, seed: u64) -> (f64, f64, f64) {
    let v: Vec<f64> = xs.iter().copied().filter(|x| !x.is_nan()).collect();
    let m = median(&v);
    if v.len() < 2 {
        return (m, m, m);
    }
    let mut rng = chorus_rng::Rng::new(seed);
    let mut sample = vec![0.0; v.len()];
    let meds: Vec<f64> = (0..resamples.max(1))
        .map(|_| {
            for s in sample.iter_mut() {
                *s = v[rng.index(v.len())];
            }
            median(&sample)
        })
        .collect();
    (m, quantile(&meds, 0.025), quantile(&meds, 0.975))
}

/// [`median_ci95`] at every grid point of aligned runs (see [`band`]).
pub fn median_band(runs_aligned: &[Vec<f64>]) -> (Vec<f64>, Vec<(f64, f64)>) {
    let len = runs_aligned.iter().map(Vec::len).max().unwrap_or(0);
    (0..len)
        .map(|i| {
            let column: Vec<f64> = runs_aligned
                .iter()
                .filter_map(|r| r.get(i).copied())
                .collect();
            let (m, lo, hi) = median_ci95(&column, 1000, 0x5eed + i as u64);
            (m, (lo, hi))
        })
        .unzip()
}
