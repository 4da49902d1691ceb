//! Equivalence with PyTorch on fixed weights: GRU (forward and every gradient), layer norm,
//! NLL with an ignore index, and the CLIP loss. The fixtures (float64 references) were made
//! once by `tools/torch/make_fixtures.py`; a missing fixture is a failure, never a skip.

use std::collections::HashMap;

use chorus_nn::{Params, Tape};
use serde_json::Value;

struct Fixture {
    meta: Value,
    tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
}

fn load(name: &str) -> Fixture {
    let path = format!("{}/tests/fixtures/{name}", env!("CARGO_MANIFEST_DIR"));
    let text =
        std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("fixture {path} missing: {e}"));
    let v: Value = serde_json::from_str(&text).expect("fixture is JSON");
    let mut tensors = HashMap::new();
    for (k, t) in v["tensors"].as_object().expect("tensors object") {
        let shape: Vec<usize> = t["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_u64().unwrap() as usize)
            .collect();
        let data: Vec<f32> = t["data"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(shape.iter().product::<usize>(), data.len(), "{name}:{k}");
        tensors.insert(k.clone(), (shape, data));
    }
    Fixture {
        meta: v["meta"].clone(),
        tensors,
    }
}

impl Fixture {
    fn t(&self, k: &str) -> &(Vec<usize>, Vec<f32>) {
        self.tensors
            .get(k)
            .unwrap_or_else(|| panic!("fixture lacks tensor {k}"))
    }
    fn add(&self, p: &mut Params, k: &str) -> chorus_nn::ParamId {
        let (s, d) = self.t(k);
        let id = p.add(k, s);
        p.get_mut(id).copy_from_slice(d);
        id
    }
}

fn assert_close(what: &str, got: &[f32], want: &[f32], tol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= tol * (1.0 + w.abs()),
            "{what}[{i}]: got {g}, torch {w}"
        );
    }
}

#[test]
fn gru_matches_torch_forward_and_gradients() {
    let f = load("gru.json");
    let mut p = Params::new();
    let names = ["x", "h0", "weight_ih", "weight_hh", "bias_ih", "bias_hh"];
    let ids: Vec<_> = names.iter().map(|n| f.add(&mut p, n)).collect();
    let mut t = Tape::new();
    let v: Vec<_> = ids.iter().map(|&id| t.param(&p, id)).collect();
    let out = t.gru(v[0], v[1], v[2], v[3], v[4], v[5], None);
    assert_close("out", t.value(out), &f.t("out").1, 2e-6);
    let seed = f.t("grad_out").1.clone();
    p.zero_grad();
    t.backward_seed(out, &seed, &mut p);
    for (n, &id) in names.iter().zip(&ids) {
        assert_close(
            &format!("grad_{n}"),
            p.grad(id),
            &f.t(&format!("grad_{n}")).1,
            2e-5,
        );
    }
}

#[test]
fn layer_norm_matches_torch() {
    let f = load("layer_norm.json");
    let eps = f.meta["eps"].as_f64().expect("meta.eps") as f32;
    let mut p = Params::new();
    let names = ["x", "weight", "bias"];
    let ids: Vec<_> = names.iter().map(|n| f.add(&mut p, n)).collect();
    let mut t = Tape::new();
    let v: Vec<_> = ids.iter().map(|&id| t.param(&p, id)).collect();
    let y = t.layer_norm(v[0], v[1], v[2], eps);
    assert_close("out", t.value(y), &f.t("out").1, 2e-6);
    p.zero_grad();
    t.backward_seed(y, &f.t("grad_out").1.clone(), &mut p);
    for (n, &id) in names.iter().zip(&ids) {
        assert_close(
            &format!("grad_{n}"),
            p.grad(id),
            &f.t(&format!("grad_{n}")).1,
            2e-5,
        );
    }
}

#[test]
fn nll_with_ignore_index_matches_torch() {
    let f = load("nll_ignore.json");
    let ignore = f.meta["ignore_index"].as_u64().expect("meta.ignore_index") as u32;
    let mut p = Params::new();
    let logits = f.add(&mut p, "logits");
    let mut t = Tape::new();
    let x = t.param(&p, logits);
    let targets = t.ids_from_f32(&f.t("targets").1);
    assert!(
        t.ids_slice(targets).contains(&ignore),
        "fixture should exercise the ignore index"
    );
    let lp = t.log_softmax(x);
    let loss = t.nll(lp, targets, Some(ignore));
    assert_close("loss", t.value(loss), &f.t("loss").1, 2e-6);
    p.zero_grad();
    t.backward(loss, &mut p);
    assert_close("grad_logits", p.grad(logits), &f.t("grad_logits").1, 2e-6);
}

#[test]
fn clip_loss_matches_torch() {
    let f = load("clip_loss.json");
    let temp = f.meta["temperature"].as_f64().expect("meta.temperature") as f32;
    let mut p = Params::new();
    let a = f.add(&mut p, "a");
    let b = f.add(&mut p, "b");
    let mut t = Tape::new();
    let (av, bv) = (t.param(&p, a), t.param(&p, b));
    let sim = t.cosine_matrix(av, bv);
    let sim = t.scale(sim, temp);
    assert_close("sim", t.value(sim), &f.t("sim").1, 2e-6);
    let loss = t.clip_loss(av, bv, temp);
    assert_close("loss", t.value(loss), &f.t("loss").1, 2e-6);
    p.zero_grad();
    t.backward(loss, &mut p);
    assert_close("grad_a", p.grad(a), &f.t("grad_a").1, 2e-5);
    assert_close("grad_b", p.grad(b), &f.t("grad_b").1, 2e-5);
}
