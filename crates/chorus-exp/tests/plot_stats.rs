//! Tests of `chorus_exp::stats` (against hand-computed and numpy values) and
//! `chorus_exp::plot` (valid PNGs of the right size, with coloured data and rendered text).

use std::path::PathBuf;

use chorus_exp::plot::{self, Curve, PlotError, Strip};
use chorus_exp::stats;

const EPS: f64 = 1e-12;

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= EPS * (1.0 + b.abs())
}

fn assert_vec(actual: &[f64], expected: &[f64]) {
    assert_eq!(actual.len(), expected.len(), "{actual:?} vs {expected:?}");
    for (a, e) in actual.iter().zip(expected) {
        assert!(
            (a.is_nan() && e.is_nan()) || close(*a, *e),
            "{actual:?} vs {expected:?}"
        );
    }
}

// ---------------------------------------------------------------- stats

#[test]
fn mean_and_sample_std_by_hand() {
    let xs = [2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0];
    // Sum of squared deviations from the mean 5 is 32; sample std = sqrt(32 / 7).
    // numpy: np.std(xs, ddof=1) = 2.138089935299395
    assert!(close(stats::mean(&xs), 5.0));
    assert!(close(stats::std(&xs), (32.0f64 / 7.0).sqrt()));
    assert!(close(stats::std(&xs), 2.138089935299395));
    let (m, s) = stats::mean_std(&xs);
    assert!(close(m, 5.0) && close(s, (32.0f64 / 7.0).sqrt()));
}

#[test]
fn std_is_zero_below_two_values_and_mean_nan_on_empty() {
    assert_eq!(stats::std(&[]), 0.0);
    assert_eq!(stats::std(&[3.0]), 0.0);
    assert!(stats::mean(&[]).is_nan());
    let (m, s) = stats::mean_std(&[f64::NAN]);
    assert!(m.is_nan());
    assert_eq!(s, 0.0);
}

#[test]
fn nan_values_are_ignored() {
    let xs = [1.0, f64::NAN, 3.0];
    assert!(close(stats::mean(&xs), 2.0));
    assert!(close(stats::std(&xs), 2.0f64.sqrt()));
    assert!(close(stats::median(&xs), 2.0));
    // numpy: np.nanquantile([nan, 4, 1, 2, 3], 0.25) = 1.75
    assert!(close(
        stats::quantile(&[f64::NAN, 4.0, 1.0, 2.0, 3.0], 0.25),
        1.75
    ));
    assert!(stats::median(&[f64::NAN, f64::NAN]).is_nan());
}

#[test]
fn quantile_matches_numpy_linear() {
    // numpy: np.quantile([1, 2, 3, 4], [0.25, 0.5, 0.9]) = [1.75, 2.5, 3.7]
    let xs = [4.0, 1.0, 3.0, 2.0];
    assert!(close(stats::quantile(&xs, 0.25), 1.75));
    assert!(close(stats::quantile(&xs, 0.5), 2.5));
    assert!(close(stats::quantile(&xs, 0.9), 3.7));
    assert!(close(stats::quantile(&xs, 0.0), 1.0));
    assert!(close(stats::quantile(&xs, 1.0), 4.0));
    // numpy: np.quantile([3, 1, 2, 10, 7], 0.3) = 2.2 and (.., 0.75) = 7.0
    let ys = [3.0, 1.0, 2.0, 10.0, 7.0];
    assert!(close(stats::quantile(&ys, 0.3), 2.2));
    assert!(close(stats::quantile(&ys, 0.75), 7.0));
    assert!(close(stats::median(&ys), 3.0));
    assert!(close(stats::median(&xs), 2.5));
    assert!(stats::quantile(&xs, 1.5).is_nan());
    assert!(stats::quantile(&xs, -0.1).is_nan());
    assert!(stats::quantile(&xs, f64::NAN).is_nan());
    assert!(stats::quantile(&[], 0.5).is_nan());
    assert!(close(stats::quantile(&[7.0], 0.3), 7.0));
}

#[test]
fn align_last_takes_the_last_value_at_or_before_each_grid_point() {
    let runs = vec![
        vec![(0.0, 1.0), (10.0, 2.0), (20.0, 3.0)],
        vec![(15.0, 20.0), (5.0, 10.0)], // unsorted on purpose
        vec![],
    ];
    let grid = [0.0, 5.0, 10.0, 12.0, 20.0, 25.0];
    let aligned = stats::align_last(&runs, &grid);
    assert_eq!(aligned.len(), 3);
    assert_vec(&aligned[0], &[1.0, 1.0, 2.0, 2.0, 3.0, 3.0]);
    assert_vec(&aligned[1], &[f64::NAN, 10.0, 10.0, 10.0, 20.0, 20.0]);
    assert_vec(&aligned[2], &[f64::NAN; 6]);
}

#[test]
fn align_last_later_point_wins_at_equal_x_and_nan_x_is_ignored() {
    let runs = vec![vec![(1.0, 5.0), (1.0, 6.0), (f64::NAN, 100.0)]];
    let aligned = stats::align_last(&runs, &[0.5, 1.0, 2.0]);
    assert_vec(&aligned[0], &[f64::NAN, 6.0, 6.0]);
}

#[test]
fn band_over_aligned_runs_ignores_nan() {
    let aligned = vec![vec![1.0, 1.0, 2.0], vec![f64::NAN, 10.0, 4.0, 8.0], vec![]];
    let (m, s) = stats::band(&aligned);
    assert_vec(&m, &[1.0, 5.5, 3.0, 8.0]);
    // numpy: np.std([1, 10], ddof=1) = 6.363961030678928; np.std([2, 4], ddof=1) = sqrt(2)
    assert_vec(&s, &[0.0, 6.363961030678928, 2.0f64.sqrt(), 0.0]);
    let (m, s) = stats::band(&[vec![f64::NAN]]);
    assert!(m[0].is_nan());
    assert_eq!(s, vec![0.0]);
    assert_eq!(stats::band(&[]), (vec![], vec![]));
}

#[test]
fn moving_average_is_trailing_and_skips_nan() {
    let xs = [1.0, 2.0, 3.0, 4.0, 5.0];
    assert_vec(&stats::moving_average(&xs, 2), &[1.0, 1.5, 2.5, 3.5, 4.5]);
    assert_vec(&stats::moving_average(&xs, 3), &[1.0, 1.5, 2.0, 3.0, 4.0]);
    assert_vec(&stats::moving_average(&xs, 0), &xs);
    assert_vec(&stats::moving_average(&xs, 10), &[1.0, 1.5, 2.0, 2.5, 3.0]);
    assert_vec(
        &stats::moving_average(&[1.0, f64::NAN, 3.0, f64::NAN, f64::NAN], 2),
        &[1.0, 1.0, 3.0, 3.0, f64::NAN],
    );
    assert!(stats::moving_average(&[], 3).is_empty());
}

// ---------------------------------------------------------------- plots

fn out_path(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("plot_stats");
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// Decodes an RGB(A) 8-bit PNG into (width, height, rgb rows).
fn decode(path: &PathBuf) -> (u32, u32, Vec<[u8; 3]>) {
    let bytes = std::fs::read(path).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "PNG signature");
    let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
        .read_info()
        .unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.bit_depth, png::BitDepth::Eight);
    let channels = info.color_type.samples();
    let pixels = buf[..info.buffer_size()]
        .chunks(channels)
        .map(|p| [p[0], p[1], p[2]])
        .collect();
    (info.width, info.height, pixels)
}

/// Pixels in `x0..x1 × y0..y1` satisfying `pred`.
fn count(
    (w, _, px): &(u32, u32, Vec<[u8; 3]>),
    (x0, x1): (u32, u32),
    (y0, y1): (u32, u32),
    pred: impl Fn([u8; 3]) -> bool,
) -> usize {
    (y0..y1)
        .flat_map(|y| (x0..x1).map(move |x| (x, y)))
        .filter(|&(x, y)| pred(px[(y * w + x) as usize]))
        .count()
}

fn saturated(p: [u8; 3]) -> bool {
    let (lo, hi) = (p.iter().min().unwrap(), p.iter().max().unwrap());
    hi - lo > 60
}

fn dark(p: [u8; 3]) -> bool {
    p.iter().all(|&c| c < 100)
}

fn ramp_curve(label: &str, scale: f64) -> Curve {
    let x: Vec<f64> = (0..50).map(|i| i as f64 * 1000.0).collect();
    let mean: Vec<f64> = (0..50).map(|i| scale * (i as f64 / 49.0)).collect();
    let std = vec![0.1 * scale; 50];
    Curve {
        label: label.into(),
        x,
        mean,
        std,
        band: Vec::new(),
    }
}

#[test]
fn curves_png_has_expected_size_coloured_curve_and_text() {
    let path = out_path("curves_single.png");
    plot::curves_png(
        &path,
        "Climbing game",
        "environment steps",
        "return",
        &[ramp_curve("qmix+jim", 1.0)],
    )
    .unwrap();
    let img = decode(&path);
    assert_eq!((img.0, img.1), plot::CURVES_SIZE);
    // The plotting area (inside the axes) holds the curve's red line and band.
    let coloured = count(&img, (100, 780), (50, 440), saturated);
    assert!(coloured > 500, "only {coloured} coloured pixels");
    let red = count(&img, (100, 780), (50, 440), |p| p == [214, 39, 40]);
    assert!(red > 100, "only {red} pixels of the qmix+jim red");
    // The title and tick labels are rendered text: dark pixels above the plot and left of it.
    assert!(count(&img, (0, 800), (0, 40), dark) > 50, "no title text");
    assert!(
        count(&img, (0, 60), (40, 460), dark) > 50,
        "no y tick labels"
    );
}

#[test]
fn curves_png_several_curves_with_nan_and_empty_inputs() {
    let mut gappy = ramp_curve("qmix+lim", 2.0);
    gappy.mean[10] = f64::NAN;
    gappy.std[20] = f64::INFINITY;
    gappy.x[30] = f64::NAN;
    let no_band = Curve {
        std: vec![],
        ..ramp_curve("qmix", 0.5)
    };
    let curves = [no_band, gappy, ramp_curve("qmix+jim", 1.5)];
    let path = out_path("curves_three.png");
    plot::curves_png(&path, "Three algorithms", "steps", "return", &curves).unwrap();
    assert_eq!(decode(&path).0, plot::CURVES_SIZE.0);

    let all_nan = Curve {
        label: "nan".into(),
        x: vec![f64::NAN; 3],
        mean: vec![1.0, f64::NAN, 2.0],
        std: vec![f64::NAN; 3],
        band: Vec::new(),
    };
    for (name, curves) in [
        ("curves_empty.png", vec![]),
        ("curves_nan.png", vec![all_nan]),
    ] {
        let path = out_path(name);
        plot::curves_png(&path, "empty", "x", "y", &curves).unwrap();
        assert_eq!((decode(&path).0, decode(&path).1), plot::CURVES_SIZE);
    }
}

#[test]
fn curves_png_rejects_mismatched_lengths() {
    let bad = Curve {
        label: "bad".into(),
        x: vec![0.0, 1.0],
        mean: vec![0.0],
        std: vec![],
        band: Vec::new(),
    };
    let err = plot::curves_png(&out_path("bad.png"), "t", "x", "y", &[bad]).unwrap_err();
    assert!(matches!(err, PlotError::InvalidInput(_)), "{err}");
    let bad_std = Curve {
        std: vec![0.0],
        ..ramp_curve("qmix", 1.0)
    };
    let err = plot::curves_png(&out_path("bad.png"), "t", "x", "y", &[bad_std]).unwrap_err();
    assert!(matches!(err, PlotError::InvalidInput(_)), "{err}");
}

#[test]
fn curve_from_aligned_runs() {
    let grid = [0.0, 1.0, 2.0];
    let runs = stats::align_last(&[vec![(0.0, 1.0), (2.0, 3.0)], vec![(1.0, 5.0)]], &grid);
    let c = Curve::from_aligned("qmix", &grid, &runs);
    assert_vec(&c.mean, &[1.0, 3.0, 4.0]);
    assert_vec(&c.std, &[0.0, 8.0f64.sqrt(), 2.0f64.sqrt()]);
    assert_eq!(c.x, grid.to_vec());
}

#[test]
fn strip_png_has_expected_size_and_coloured_dots() {
    let groups = [
        Strip {
            label: "qmix".into(),
            values: vec![1.0, 1.2, 0.8, 1.1, 0.9],
        },
        Strip {
            label: "qmix+lim".into(),
            values: vec![1.5, 1.7, f64::NAN, 1.6],
        },
        Strip {
            label: "qmix+jim".into(),
            values: vec![2.0, 2.4, 2.2, 1.9, 2.1],
        },
        Strip {
            label: "none".into(),
            values: vec![],
        },
    ];
    let path = out_path("strip.png");
    plot::strip_png(&path, "Final return", "return", &groups).unwrap();
    let img = decode(&path);
    assert_eq!((img.0, img.1), plot::CURVES_SIZE);
    assert!(count(&img, (90, 790), (40, 450), saturated) > 300);
    // Group labels under the axis.
    assert!(
        count(&img, (90, 790), (455, 500), dark) > 50,
        "no group labels"
    );

    let path = out_path("strip_empty.png");
    plot::strip_png(&path, "nothing", "return", &[]).unwrap();
    assert_eq!(decode(&path).1, plot::CURVES_SIZE.1);
}

#[test]
fn heatmap_png_has_expected_size_and_colours() {
    // The climbing game's payoff matrix (Claus & Boutilier), rows = agent 1's action.
    let payoff = [11.0, -30.0, 0.0, -30.0, 7.0, 6.0, 0.0, 0.0, 5.0];
    let path = out_path("heatmap.png");
    plot::heatmap_png(
        &path,
        "Climbing game reward",
        "agent 0 action",
        "agent 1 action",
        3,
        3,
        &payoff,
    )
    .unwrap();
    let img = decode(&path);
    assert_eq!((img.0, img.1), plot::HEATMAP_SIZE);
    // The lowest value is viridis' dark purple, the highest its yellow.
    assert!(count(&img, (0, 600), (0, 550), |p| p == [68, 1, 84]) > 1000);
    assert!(count(&img, (0, 600), (0, 550), |p| p == [253, 231, 37]) > 1000);

    let mut big: Vec<f64> = (0..40 * 30).map(|i| (i as f64 * 0.01).sin()).collect();
    big[7] = f64::NAN;
    let path = out_path("heatmap_big.png");
    plot::heatmap_png(&path, "big", "x", "y", 30, 40, &big).unwrap();
    assert_eq!((decode(&path).0, decode(&path).1), plot::HEATMAP_SIZE);

    let path = out_path("heatmap_nan.png");
    plot::heatmap_png(&path, "nan", "x", "y", 1, 2, &[f64::NAN, f64::NAN]).unwrap();
    assert_eq!(decode(&path).0, plot::HEATMAP_SIZE.0);
}

#[test]
fn heatmap_png_rejects_bad_shapes() {
    for (rows, cols, n) in [(2, 2, 3), (0, 3, 0), (3, 0, 0)] {
        let err = plot::heatmap_png(
            &out_path("bad_hm.png"),
            "t",
            "x",
            "y",
            rows,
            cols,
            &vec![0.0; n],
        )
        .unwrap_err();
        assert!(matches!(err, PlotError::InvalidInput(_)), "{err}");
    }
}

#[test]
fn unwritable_path_is_an_io_error() {
    let path = out_path("no-such-dir").join("sub").join("x.png");
    let err = plot::curves_png(&path, "t", "x", "y", &[ramp_curve("qmix", 1.0)]).unwrap_err();
    assert!(matches!(err, PlotError::Io { .. }), "{err}");
    let err = plot::strip_png(&path, "t", "y", &[]).unwrap_err();
    assert!(matches!(err, PlotError::Io { .. }), "{err}");
    let err = plot::heatmap_png(&path, "t", "x", "y", 1, 1, &[1.0]).unwrap_err();
    assert!(matches!(err, PlotError::Io { .. }), "{err}");
}

#[test]
fn algorithm_colours_are_fixed_and_distinct() {
    let q = plot::algorithm_colour("qmix", 5);
    assert_eq!(q, plot::algorithm_colour(" QMIX ", 0));
    let lim = plot::algorithm_colour("qmix+lim", 0);
    let jim = plot::algorithm_colour("qmix+jim", 0);
    assert!(q != lim && lim != jim && q != jim);
    assert_ne!(
        plot::algorithm_colour("a", 0),
        plot::algorithm_colour("b", 1)
    );
}

#[test]
fn climbing_levels_have_the_stated_positive_cells() {
    use chorus_exp::experiment::climbing_landscape;
    for (preset, cells) in [
        ("2a-c50", 9),
        ("2a-c70", 9),
        ("2a-c90", 9),
        ("2a-c100", 5),
        ("2a-c150", 5),
        ("2a-c200", 1),
    ] {
        let (frac, d, grid) = climbing_landscape(&format!("climbing_grid/{preset}")).unwrap();
        assert_eq!(d, 40);
        let n = grid.iter().filter(|&&r| r > 0.0).count();
        assert_eq!(n, cells, "{preset}");
        assert!((frac - cells as f64 / 1600.0).abs() < 1e-12);
    }
    assert!(climbing_landscape("climbing_grid/4a-c0.9").is_none());
}

#[test]
fn every_shipped_config_loads() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        let text = std::fs::read_to_string(&p).unwrap();
        if text.contains("[experiment]") {
            let f = chorus_exp::experiment::load(&p).unwrap();
            for budget in f.budget.keys() {
                let o = chorus_exp::experiment::ExperimentOptions {
                    budget: budget.clone(),
                    seeds: Some(1),
                    first_seed: 1,
                    jobs: 1,
                    settings: None,
                    algorithms: None,
                    sets: Vec::new(),
                    out: std::env::temp_dir(),
                    progress: false,
                };
                let (_, jobs) = chorus_exp::experiment::plan(&p, &f, &o)
                    .unwrap_or_else(|e| panic!("{}: {e:#}", p.display()));
                assert!(!jobs.is_empty());
            }
        } else {
            chorus_exp::config::Config::load(&p, &[])
                .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        }
        n += 1;
    }
    assert!(n >= 10, "{n} configs");
}

/// The median's bootstrap interval contains the median, lies within the data's range, is
/// narrow for many values, and is a single point for one value.
#[test]
fn median_ci95_brackets_the_median() {
    let xs = [1.0, 2.0, 3.0, 4.0, 100.0, f64::NAN];
    let (m, lo, hi) = chorus_exp::stats::median_ci95(&xs, 2000, 7);
    assert_eq!(m, 3.0);
    assert!(lo <= m && m <= hi, "{lo} {m} {hi}");
    assert!(lo >= 1.0 && hi <= 100.0, "{lo} {hi}");
    // 41 values 0..40: the interval of the median is narrow around 20
    let many: Vec<f64> = (0..41).map(|i| i as f64).collect();
    let (m, lo, hi) = chorus_exp::stats::median_ci95(&many, 2000, 7);
    assert_eq!(m, 20.0);
    assert!(lo >= 12.0 && hi <= 28.0 && lo < m && m < hi, "{lo} {hi}");
    assert_eq!(
        chorus_exp::stats::median_ci95(&[5.0], 100, 1),
        (5.0, 5.0, 5.0)
    );
    let (b, band) = chorus_exp::stats::median_band(&[vec![1.0, 2.0], vec![3.0, 4.0], vec![5.0]]);
    assert_eq!(b, vec![3.0, 3.0]);
    assert!(band[0].0 <= 3.0 && band[0].1 >= 3.0);
}

/// A curve with an explicit (low, high) band draws it (pixels in the curve's colour outside
/// the line) and a band of the wrong length is an input error.
#[test]
fn curves_png_draws_explicit_bands() {
    let mut c = ramp_curve("language", 1.0);
    c.std.clear();
    c.band = c.mean.iter().map(|&m| (m - 0.3, m + 0.3)).collect();
    let path = out_path("curves_band.png");
    plot::curves_png(&path, "band", "steps", "return", &[c.clone()]).unwrap();
    assert_eq!(decode(&path).0, plot::CURVES_SIZE.0);
    c.band.pop();
    let err = plot::curves_png(&out_path("bad_band.png"), "t", "x", "y", &[c]).unwrap_err();
    assert!(matches!(err, PlotError::InvalidInput(_)), "{err}");
}

/// `chorus experiment --set` reaches every run's config, after the file's overrides, and a
/// mistyped key fails at planning, naming the key.
#[test]
fn experiment_sets_reach_every_run_and_bad_keys_are_named() {
    let p =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/fig4.5-authors.toml");
    let f = chorus_exp::experiment::load(&p).unwrap();
    let mut o = chorus_exp::experiment::ExperimentOptions {
        budget: "quick".into(),
        seeds: Some(2),
        first_seed: 1,
        jobs: 1,
        settings: Some(vec!["climbing_grid/2a-c100".into()]),
        algorithms: Some(vec!["qmix".into(), "qmix+jim".into()]),
        sets: vec!["value.episode_copies=2".into(), "run.frames=1000".into()],
        out: std::env::temp_dir(),
        progress: false,
    };
    let (base, jobs) = chorus_exp::experiment::plan(&p, &f, &o).unwrap();
    assert_eq!(jobs.len(), 4);
    for j in &jobs {
        let c = chorus_exp::config::Config::load(&base, &j.sets).unwrap();
        assert_eq!(c.value.episode_copies, 2, "{}", j.algorithm);
        // the budget's 400k frames is overridden: --set comes after the file
        assert_eq!(c.run.frames, 1000, "{}", j.algorithm);
    }
    o.sets = vec!["value.episode_copy=2".into()];
    let e = format!(
        "{:#}",
        chorus_exp::experiment::plan(&p, &f, &o).err().unwrap()
    );
    assert!(e.contains("value.episode_copy"), "{e}");
}

/// `experiment.algorithms_from` starts from another file's algorithms: `fig4.5-authors` runs
/// exactly `fig4.5`'s; own entries replace same-named ones and append the rest; a loop or a
/// missing file is an error naming it.
#[test]
fn algorithms_from_reuses_replaces_appends_and_reports_loops() {
    let cfg = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let a = chorus_exp::experiment::load(&cfg.join("fig4.5-authors.toml")).unwrap();
    let b = chorus_exp::experiment::load(&cfg.join("fig4.5.toml")).unwrap();
    let names = |f: &chorus_exp::experiment::ExperimentFile| {
        f.algorithm
            .iter()
            .map(|x| (x.name.clone(), x.set.clone()))
            .collect::<Vec<_>>()
    };
    assert_eq!(names(&a), names(&b));
    assert!(a.algorithm.len() >= 3);

    let dir = std::env::temp_dir().join(format!("chorus-algfrom-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let head = |name: &str, from: &str| {
        format!(
            "[experiment]\nname = \"{name}\"\nfigure = \"x\"\nbase = \"climbing.toml\"\n\
             algorithms_from = \"{from}\"\nsettings = [\"climbing_grid/2a-c30\"]\n\
             [budget.quick]\n\"run.frames\" = 1000\n"
        )
    };
    let own = "[[algorithm]]\nname = \"qmix\"\n[algorithm.set]\n\"value.lr\" = 0.001\n\
               [[algorithm]]\nname = \"vdn\"\n[algorithm.set]\n\"algo.name\" = \"vdn\"\n";
    let from = cfg.join("fig4.5.toml");
    std::fs::write(dir.join("v.toml"), head("v", from.to_str().unwrap()) + own).unwrap();
    let v = chorus_exp::experiment::load(&dir.join("v.toml")).unwrap();
    let got: Vec<&str> = v.algorithm.iter().map(|x| x.name.as_str()).collect();
    let mut want: Vec<&str> = b.algorithm.iter().map(|x| x.name.as_str()).collect();
    want.push("vdn");
    assert_eq!(got, want);
    assert_eq!(
        v.algorithm[0]
            .set
            .get("value.lr")
            .and_then(|x| x.as_float()),
        Some(0.001)
    );
    assert!(
        v.algorithm[0].set.get("algo.intrinsic").is_none(),
        "replaced, not merged"
    );

    // writes `name.toml` and returns the error its load gives
    let load_err = |name: &str, text: String| {
        let p = dir.join(format!("{name}.toml"));
        std::fs::write(&p, text).unwrap();
        format!("{:#}", chorus_exp::experiment::load(&p).err().unwrap())
    };
    std::fs::write(dir.join("q.toml"), head("q", "p.toml")).unwrap();
    let e = load_err("p", head("p", "q.toml"));
    assert!(e.contains("loops back"), "{e}");
    let e = load_err("m", head("m", "missing.toml"));
    assert!(e.contains("missing.toml"), "{e}");
    let twice = own.to_string() + "[[algorithm]]\nname = \"vdn\"\n";
    let e = load_err("t", head("t", from.to_str().unwrap()) + &twice);
    assert!(e.contains("`vdn` defined twice"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// An experiment's `[set]` reaches every job, on levels without a `[setting.…]` block too:
/// `fig4.5-authors` plays the authors' game and `climbing-plateau-start` starts on the plateau
/// on any 2-agent level `--settings` picks; on the 4-agent preset the latter's environment
/// cannot be built, and planning (which builds each job's environment) fails, naming the key
/// and the setting.
#[test]
fn experiment_wide_set_reaches_every_setting() {
    let cfg = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let opts = |setting: &str| chorus_exp::experiment::ExperimentOptions {
        budget: "quick".into(),
        seeds: Some(1),
        first_seed: 1,
        jobs: 1,
        settings: Some(vec![setting.into()]),
        algorithms: Some(vec!["qmix".into()]),
        sets: Vec::new(),
        out: std::env::temp_dir(),
        progress: false,
    };
    for (file, key, want) in [
        (
            "fig4.5-authors.toml",
            "authors_actions",
            serde_json::json!(true),
        ),
        (
            "climbing-plateau-start.toml",
            "start_cells",
            serde_json::json!([30, 32]),
        ),
    ] {
        let p = cfg.join(file);
        let f = chorus_exp::experiment::load(&p).unwrap();
        for level in ["2a-c30", "2a-c40", "2a-c70", "2a-c150"] {
            let (base, jobs) =
                chorus_exp::experiment::plan(&p, &f, &opts(&format!("climbing_grid/{level}")))
                    .unwrap();
            let c = chorus_exp::config::Config::load(&base, &jobs[0].sets).unwrap();
            let env = c.env_overrides().unwrap_or_default();
            assert_eq!(env.get(key), Some(&want), "{file} {level}: {env}");
        }
    }
    let p = cfg.join("climbing-plateau-start.toml");
    let f = chorus_exp::experiment::load(&p).unwrap();
    // planning builds each job's environment, so the 4-agent level fails before any run starts
    let e = format!(
        "{:#}",
        chorus_exp::experiment::plan(&p, &f, &opts("climbing_grid/4a-c0.9"))
            .err()
            .unwrap()
    );
    assert!(
        e.contains("start_cells has 2 cells for 4 agents") && e.contains("climbing_grid/4a-c0.9"),
        "{e}"
    );
}
