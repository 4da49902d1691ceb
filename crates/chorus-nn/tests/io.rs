//! safetensors parameter files: round trip, the exact layout PyTorch reads, atomic saves, and a
//! clear error for every kind of mismatch (with the store left untouched).

use std::path::PathBuf;

use chorus_nn::io::{from_bytes, load, save, to_bytes};
use chorus_nn::{NnError, Params};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

/// A fresh, empty folder for one test, removed again when the test ends.
struct Scratch(PathBuf);

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

impl std::ops::Deref for Scratch {
    type Target = PathBuf;
    fn deref(&self) -> &PathBuf {
        &self.0
    }
}

fn scratch(test: &str) -> Scratch {
    let dir = std::env::temp_dir().join(format!("chorus-nn-io-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    Scratch(dir)
}

/// The store of a tiny agent: Linear(3→2) and a GRU-like tensor, filled with distinct values.
fn model() -> Params {
    let mut p = Params::new();
    p.add("agent.fc.weight", &[2, 3]);
    p.add("agent.fc.bias", &[2]);
    p.add("agent.gru.weight_hh", &[6, 2]);
    for (i, x) in p.data.iter_mut().enumerate() {
        *x = (i as f32 - 7.5) * 0.37 + 1e-3 * (i * i) as f32;
    }
    p
}

fn zeroed() -> Params {
    let mut p = model();
    p.data.fill(0.0);
    p
}

fn bytes_of(xs: &[f32]) -> Vec<u8> {
    xs.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// A safetensors file with the given (name, dtype, shape, raw bytes).
fn write_raw(path: &std::path::Path, tensors: &[(&str, Dtype, Vec<usize>, Vec<u8>)]) {
    let views: Vec<(String, TensorView)> = tensors
        .iter()
        .map(|(n, d, s, b)| (n.to_string(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    std::fs::write(path, safetensors::tensor::serialize(views, None).unwrap()).unwrap();
}

#[test]
fn round_trip_is_bit_exact() {
    let dir = scratch("round_trip");
    let path = dir.join("agent.safetensors");
    let src = model();
    save(&src, &path).unwrap();
    let mut dst = zeroed();
    load(&mut dst, &path).unwrap();
    assert_eq!(
        src.data.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
        dst.data.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
    );
    // In memory too.
    let mut dst = zeroed();
    from_bytes(&mut dst, &to_bytes(&src).unwrap(), "<memory>").unwrap();
    assert_eq!(src.data, dst.data);
}

#[test]
fn file_layout_is_standard_safetensors() {
    // What safetensors.torch.load_file sees: every name, F32, PyTorch shapes, little-endian data.
    let src = model();
    let bytes = to_bytes(&src).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(st.len(), 3);
    let v = st.tensor("agent.gru.weight_hh").unwrap();
    assert_eq!(v.dtype(), Dtype::F32);
    assert_eq!(v.shape(), &[6, 2]);
    let id = src.find("agent.gru.weight_hh").unwrap();
    assert_eq!(v.data(), bytes_of(src.get(id)).as_slice());
    // Header: 8-byte little-endian length, then JSON.
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&bytes[8..8 + n]).unwrap();
    assert!(header.contains("\"agent.fc.bias\""), "{header}");
    assert!(header.contains("\"F32\""), "{header}");
}

#[test]
fn save_replaces_atomically_and_leaves_no_temporary_files() {
    let dir = scratch("atomic");
    let path = dir.join("ckpt.safetensors");
    save(&zeroed(), &path).unwrap();
    let src = model();
    save(&src, &path).unwrap();
    let names: Vec<String> = std::fs::read_dir(&*dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, vec!["ckpt.safetensors".to_string()]);
    let mut dst = zeroed();
    load(&mut dst, &path).unwrap();
    assert_eq!(dst.data, src.data);
}

#[test]
fn save_into_missing_folder_is_an_io_error_naming_the_path() {
    let dir = scratch("missing_dir");
    let path = dir.join("no/such/folder/x.safetensors");
    match save(&model(), &path) {
        Err(NnError::Io { path: p, .. }) => assert!(p.ends_with("no/such/folder/x.safetensors")),
        other => panic!("expected Io error, got {other:?}"),
    }
}

#[test]
fn load_of_missing_file_is_an_io_error_naming_the_path() {
    let dir = scratch("missing_file");
    let path = dir.join("absent.safetensors");
    let err = load(&mut zeroed(), &path).unwrap_err();
    assert!(matches!(&err, NnError::Io { path: p, .. } if p.ends_with("absent.safetensors")));
    assert!(err.to_string().contains("absent.safetensors"));
}

#[test]
fn garbage_is_a_format_error() {
    let dir = scratch("garbage");
    let path = dir.join("bad.safetensors");
    std::fs::write(&path, b"definitely not a safetensors file").unwrap();
    let mut p = model();
    let before = p.data.clone();
    let err = load(&mut p, &path).unwrap_err();
    assert!(matches!(&err, NnError::Format { path: q, .. } if q.ends_with("bad.safetensors")));
    assert_eq!(p.data, before);
}

#[test]
fn missing_tensor_is_a_param_error_and_changes_nothing() {
    let dir = scratch("missing_tensor");
    let path = dir.join("partial.safetensors");
    let src = model();
    let fc_w = bytes_of(src.get(src.find("agent.fc.weight").unwrap()));
    let fc_b = bytes_of(src.get(src.find("agent.fc.bias").unwrap()));
    write_raw(
        &path,
        &[
            ("agent.fc.weight", Dtype::F32, vec![2, 3], fc_w),
            ("agent.fc.bias", Dtype::F32, vec![2], fc_b),
        ],
    );
    let mut dst = zeroed();
    let err = load(&mut dst, &path).unwrap_err();
    match &err {
        NnError::Param { name, reason } => {
            assert_eq!(name, "agent.gru.weight_hh");
            assert!(reason.contains("missing"), "{reason}");
        }
        other => panic!("expected Param error, got {other:?}"),
    }
    // Validation happens before any copy: the tensors present in the file were not loaded.
    assert!(dst.data.iter().all(|&x| x == 0.0));
}

#[test]
fn extra_tensor_is_a_param_error() {
    let dir = scratch("extra_tensor");
    let path = dir.join("extra.safetensors");
    let mut bigger = model();
    bigger.add("mixer.hyper_b1.weight", &[4, 2]);
    save(&bigger, &path).unwrap();
    let err = load(&mut zeroed(), &path).unwrap_err();
    match &err {
        NnError::Param { name, reason } => {
            assert_eq!(name, "mixer.hyper_b1.weight");
            assert!(reason.contains("not in the model"), "{reason}");
        }
        other => panic!("expected Param error, got {other:?}"),
    }
}

#[test]
fn shape_mismatch_is_a_shape_error_with_both_shapes() {
    let dir = scratch("shape");
    let path = dir.join("shape.safetensors");
    // Same element count (6), transposed shape: a silent reinterpretation would be wrong.
    let mut other = Params::new();
    other.add("agent.fc.weight", &[3, 2]);
    other.add("agent.fc.bias", &[2]);
    other.add("agent.gru.weight_hh", &[6, 2]);
    save(&other, &path).unwrap();
    let err = load(&mut zeroed(), &path).unwrap_err();
    match &err {
        NnError::Shape {
            context,
            expected,
            got,
        } => {
            assert!(context.contains("agent.fc.weight"), "{context}");
            assert!(context.contains("shape.safetensors"), "{context}");
            assert_eq!(expected, &vec![2, 3]);
            assert_eq!(got, &vec![3, 2]);
        }
        other => panic!("expected Shape error, got {other:?}"),
    }
}

#[test]
fn wrong_dtype_is_a_format_error() {
    let dir = scratch("dtype");
    let path = dir.join("f64.safetensors");
    let src = model();
    let mut tensors = Vec::new();
    for info in src.infos() {
        let vals = &src.data[info.offset..info.offset + info.len];
        let (dtype, bytes) = if info.name == "agent.fc.bias" {
            let b: Vec<u8> = vals
                .iter()
                .flat_map(|&x| (x as f64).to_le_bytes())
                .collect();
            (Dtype::F64, b)
        } else {
            (Dtype::F32, bytes_of(vals))
        };
        tensors.push((info.name.as_str(), dtype, info.shape.clone(), bytes));
    }
    write_raw(&path, &tensors);
    let err = load(&mut zeroed(), &path).unwrap_err();
    match &err {
        NnError::Format { path: p, reason } => {
            assert!(p.ends_with("f64.safetensors"));
            assert!(
                reason.contains("agent.fc.bias") && reason.contains("F64"),
                "{reason}"
            );
        }
        other => panic!("expected Format error, got {other:?}"),
    }
}
