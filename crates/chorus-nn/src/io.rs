//! Parameter files in the `safetensors` format (readable by PyTorch's `safetensors.torch`).
//!
//! A file holds every tensor of a [`Params`] store as little-endian `f32`, under its dotted
//! name and with its PyTorch shape. Loading fills an existing store built by the model code and
//! insists that the file describes exactly that model: every name present, no extra names, the
//! same shapes, dtype `F32`. Nothing is written into the store unless the whole file matches, so
//! a failed load leaves the model as it was.
//!
//! Saving is atomic: the bytes go to a temporary file in the destination folder, are flushed to
//! disk, and the temporary file is renamed over the destination, so a crash mid-checkpoint
//! never leaves a truncated file under the real name.

use std::collections::HashMap;
use std::fs;
use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::{NnError, Params};

fn format_err(origin: &str, reason: impl Into<String>) -> NnError {
    NnError::Format {
        path: origin.to_string(),
        reason: reason.into(),
    }
}

fn io_err(path: &Path, source: std::io::Error) -> NnError {
    NnError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Serialises every tensor of `params` to safetensors bytes (for embedding in a checkpoint).
pub fn to_bytes(params: &Params) -> Result<Vec<u8>, NnError> {
    let bytes: Vec<Vec<u8>> = params
        .infos()
        .iter()
        .map(|i| {
            params.data[i.offset..i.offset + i.len]
                .iter()
                .flat_map(|x| x.to_le_bytes())
                .collect()
        })
        .collect();
    let mut views = Vec::with_capacity(bytes.len());
    for (info, b) in params.infos().iter().zip(&bytes) {
        let view = TensorView::new(Dtype::F32, info.shape.clone(), b)
            .map_err(|e| format_err("<memory>", format!("tensor '{}': {e}", info.name)))?;
        views.push((info.name.clone(), view));
    }
    let meta = HashMap::from([("producer".to_string(), "chorus-nn".to_string())]);
    safetensors::tensor::serialize(views, Some(meta))
        .map_err(|e| format_err("<memory>", e.to_string()))
}

/// Fills `params` from safetensors `bytes`; `origin` names the source in error messages.
/// Checks names, shapes and dtypes of every tensor before writing any value.
pub fn from_bytes(params: &mut Params, bytes: &[u8], origin: &str) -> Result<(), NnError> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| format_err(origin, e.to_string()))?;
    let mut views = Vec::with_capacity(params.infos().len());
    for info in params.infos() {
        let view = st.tensor(&info.name).map_err(|_| NnError::Param {
            name: info.name.clone(),
            reason: format!("missing from {origin}"),
        })?;
        if view.dtype() != Dtype::F32 {
            return Err(format_err(
                origin,
                format!(
                    "tensor '{}' has dtype {:?}, expected F32",
                    info.name,
                    view.dtype()
                ),
            ));
        }
        if view.shape() != info.shape.as_slice() {
            return Err(NnError::Shape {
                context: format!("{origin}: parameter '{}'", info.name),
                expected: info.shape.clone(),
                got: view.shape().to_vec(),
            });
        }
        if view.data().len() != info.len * 4 {
            return Err(format_err(
                origin,
                format!(
                    "tensor '{}' has {} data bytes",
                    info.name,
                    view.data().len()
                ),
            ));
        }
        views.push(view);
    }
    if st.len() != params.infos().len() {
        let mut extra: Vec<&str> = st
            .names()
            .into_iter()
            .filter(|n| params.find(n).is_none())
            .collect();
        extra.sort_unstable();
        let name = extra.first().map(|s| s.to_string()).unwrap_or_default();
        return Err(NnError::Param {
            name,
            reason: format!(
                "in {origin} but not in the model ({} unexpected tensor(s): {})",
                extra.len(),
                extra.join(", ")
            ),
        });
    }
    let infos = params.infos().to_vec();
    for (info, view) in infos.iter().zip(views) {
        let dst = &mut params.data[info.offset..info.offset + info.len];
        for (d, c) in dst.iter_mut().zip(view.data().chunks_exact(4)) {
            *d = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        }
    }
    Ok(())
}

static TMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Writes `params` to `path` atomically (temporary file in the same folder, then rename).
pub fn save(params: &Params, path: impl AsRef<Path>) -> Result<(), NnError> {
    let path = path.as_ref();
    let bytes = to_bytes(params)?;
    write_atomic(path, &bytes)
}

/// Replaces `path` by `bytes` without ever exposing a partial file under that name.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), NnError> {
    let name = path.file_name().ok_or_else(|| {
        io_err(
            path,
            std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a file path"),
        )
    })?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => Path::new(".").to_path_buf(),
    };
    let tmp = dir.join(format!(
        ".{}.tmp-{}-{}",
        name.to_string_lossy(),
        std::process::id(),
        TMP_COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    let write = || -> std::io::Result<()> {
        let mut f = fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        fs::rename(&tmp, path)
    };
    write().map_err(|e| {
        let _ = fs::remove_file(&tmp);
        io_err(path, e)
    })
}

/// Fills `params` from the file at `path` (see [`from_bytes`] for the checks).
pub fn load(params: &mut Params, path: impl AsRef<Path>) -> Result<(), NnError> {
    let path = path.as_ref();
    let bytes = fs::read(path).map_err(|e| io_err(path, e))?;
    from_bytes(params, &bytes, &path.display().to_string())
}
