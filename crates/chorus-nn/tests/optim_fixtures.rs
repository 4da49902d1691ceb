//! Optimisers and gradient clipping against PyTorch runs (`tools/torch/make_fixtures.py`).
//!
//! Each optimiser case holds a 16-parameter vector, ten fixed gradients and torch's parameters
//! after every step, once in float64 and once in float32. Our f32 optimisers must reproduce
//! torch's float32 run to rounding (1e-6 relative) and the float64 run to f32 accuracy.

use chorus_nn::optim::{
    clip_grad_norm, clip_grad_norm_multi, Adam, AdamConfig, Optimizer, RmsProp, RmsPropConfig, Sgd,
    SgdConfig,
};
use serde_json::Value;

fn fixture(name: &str) -> Value {
    let path = format!("{}/tests/fixtures/{name}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    serde_json::from_str(&text).unwrap()
}

fn f32s(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

fn f64s(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn h(case: &Value, key: &str) -> f64 {
    case["hyper"][key].as_f64().unwrap()
}

/// Largest `|ours − torch| / (|torch| + floor)` over a vector.
fn rel_err(ours: &[f32], torch: &[f64], floor: f64) -> f64 {
    assert_eq!(ours.len(), torch.len());
    ours.iter()
        .zip(torch)
        .map(|(&a, &b)| (a as f64 - b).abs() / (b.abs() + floor))
        .fold(0.0, f64::max)
}

/// Runs every case of `file` through the optimiser `make` builds; returns the worst errors of the
/// float32 and float64 cases.
fn check_file(file: &str, make: impl Fn(&Value, usize) -> Box<dyn Optimizer>) -> (f64, f64) {
    let doc = fixture(file);
    let cases = doc["cases"].as_array().unwrap();
    assert!(cases.len() >= 4, "{file}: too few cases");
    let (mut worst32, mut worst64) = (0.0f64, 0.0f64);
    let mut warmup_cases = 0;
    for (ci, case) in cases.iter().enumerate() {
        let mut p = f32s(&case["p0"]);
        let grads = case["grads"].as_array().unwrap();
        let expected = case["params"].as_array().unwrap();
        assert_eq!(grads.len(), 10);
        let mut opt = make(case, p.len());
        let is32 = case["dtype"] == "float32";
        let scales = case["hyper"].get("lr_scale_per_step").map(f64s);
        if scales.is_some() {
            warmup_cases += 1;
        }
        for (k, (g, want)) in grads.iter().zip(expected).enumerate() {
            if let Some(s) = &scales {
                opt.set_lr_scale(s[k]);
            }
            opt.step(&mut p, &f32s(g));
            let err = rel_err(&p, &f64s(want), 1e-3);
            let tol = if is32 { 1e-6 } else { 1e-5 };
            assert!(
                err <= tol,
                "{file} case {ci} ({}) step {}: relative error {err:e} > {tol:e}",
                case["dtype"],
                k + 1
            );
            if is32 {
                worst32 = worst32.max(err);
            } else {
                worst64 = worst64.max(err);
            }
        }
        assert_eq!(opt.steps(), 10);
    }
    if file != "sgd.json" {
        assert!(warmup_cases >= 2, "{file}: no warm-up (lr multiplier) case");
    }
    eprintln!(
        "{file}: worst relative error vs torch float32 {worst32:.2e}, vs float64 {worst64:.2e}"
    );
    (worst32, worst64)
}

#[test]
fn adam_matches_torch() {
    check_file("adam.json", |c, n| {
        let cfg = AdamConfig {
            lr: h(c, "lr"),
            beta1: h(c, "beta1"),
            beta2: h(c, "beta2"),
            eps: h(c, "eps"),
            weight_decay: h(c, "weight_decay"),
        };
        Box::new(Adam::new(n, cfg).unwrap())
    });
}

#[test]
fn rmsprop_matches_torch() {
    check_file("rmsprop.json", |c, n| {
        let cfg = RmsPropConfig {
            lr: h(c, "lr"),
            alpha: h(c, "alpha"),
            eps: h(c, "eps"),
            weight_decay: h(c, "weight_decay"),
        };
        Box::new(RmsProp::new(n, cfg).unwrap())
    });
}

#[test]
fn sgd_matches_torch() {
    check_file("sgd.json", |c, n| {
        let cfg = SgdConfig {
            lr: h(c, "lr"),
            momentum: h(c, "momentum"),
            weight_decay: h(c, "weight_decay"),
        };
        Box::new(Sgd::new(n, cfg).unwrap())
    });
}

#[test]
fn fixture_cases_cover_the_requested_hyper_parameters() {
    let adam = fixture("adam.json");
    let eps: Vec<f64> = adam["cases"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| h(c, "eps"))
        .collect();
    assert!(eps.contains(&1e-5) && eps.contains(&1e-8));
    let wd = adam["cases"]
        .as_array()
        .unwrap()
        .iter()
        .any(|c| h(c, "weight_decay") == 0.01);
    assert!(wd, "adam.json lacks a weight-decay case");
    let rms = fixture("rmsprop.json");
    assert!(rms["cases"]
        .as_array()
        .unwrap()
        .iter()
        .any(|c| h(c, "lr") == 7e-4 && h(c, "alpha") == 0.99 && h(c, "eps") == 1e-8));
    let sgd = fixture("sgd.json");
    assert!(sgd["cases"]
        .as_array()
        .unwrap()
        .iter()
        .any(|c| h(c, "momentum") == 0.9));
}

#[test]
fn clip_grad_norm_matches_torch() {
    let doc = fixture("clip_grad_norm.json");
    let cases = doc["cases"].as_array().unwrap();
    let (mut clipped_cases, mut untouched_cases) = (0, 0);
    for (ci, case) in cases.iter().enumerate() {
        let max_norm = case["max_norm"].as_f64().unwrap() as f32;
        let tensors: Vec<Vec<f32>> = case["grads"].as_array().unwrap().iter().map(f32s).collect();
        let want: Vec<Vec<f64>> = case["clipped"]
            .as_array()
            .unwrap()
            .iter()
            .map(f64s)
            .collect();
        let total = case["total_norm"].as_f64().unwrap();
        let tol = 1e-6;
        // One flat buffer.
        let mut flat: Vec<f32> = tensors.concat();
        let norm = clip_grad_norm(&mut flat, max_norm);
        assert!(
            ((norm as f64 - total) / total).abs() <= tol,
            "case {ci}: norm {norm} vs torch {total}"
        );
        let want_flat: Vec<f64> = want.concat();
        let err = rel_err(&flat, &want_flat, 1e-3);
        assert!(err <= tol, "case {ci}: clipped grads off by {err:e}");
        // Several slices, one global norm.
        let mut parts = tensors.clone();
        let mut slices: Vec<&mut [f32]> = parts.iter_mut().map(|v| v.as_mut_slice()).collect();
        let norm2 = clip_grad_norm_multi(&mut slices, max_norm);
        assert_eq!(norm2, norm, "case {ci}: multi-slice norm differs");
        assert_eq!(
            parts.concat(),
            flat,
            "case {ci}: multi-slice clipping differs"
        );
        if (max_norm as f64) < total {
            clipped_cases += 1;
        } else {
            untouched_cases += 1;
            assert_eq!(
                flat,
                tensors.concat(),
                "case {ci}: no-op case changed grads"
            );
        }
    }
    assert!(clipped_cases >= 2 && untouched_cases >= 2);
}
