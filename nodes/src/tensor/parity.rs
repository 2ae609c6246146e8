//! The numerical vectors recorded from the published PyTorch
//! code (`../shared/parity`, README there). Read from `$MVSFLOW_PARITY_DIR`,
//! default `../shared/parity/public` beside the project root. Outside CI a
//! missing directory skips the test with a message; under CI it fails.

use std::collections::HashMap;
use std::path::PathBuf;

use safetensors::{Dtype, SafeTensors};

pub fn parity_dir() -> Option<PathBuf> {
    let dir = match std::env::var_os("MVSFLOW_PARITY_DIR") {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/parity/public"),
    };
    if dir.is_dir() {
        return Some(dir);
    }
    if std::env::var_os("CI").is_some() {
        panic!(
            "parity vectors not found at {} (CI never skips parity tests)",
            dir.display()
        );
    }
    eprintln!(
        "SKIPPED: parity vectors not found at {}; set MVSFLOW_PARITY_DIR",
        dir.display()
    );
    None
}

/// A recorded tensor, converted to f32 (u8, bool and f64 too), with its shape.
#[derive(Clone, Debug)]
pub struct Recorded {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
    /// The f64 values when the file stored f64 (e.g. `output.disp`).
    pub data_f64: Option<Vec<f64>>,
}

/// Every tensor of one vector file (`test_scale1`, `directcorr`, ...).
pub struct Vectors {
    pub tensors: HashMap<String, Recorded>,
}

impl Vectors {
    /// The vectors of `file` (e.g. `test_scale1`) in the parity directory;
    /// `None` (with a message) when the directory is absent outside CI.
    pub fn load(file: &str) -> Option<Vectors> {
        let path = parity_dir()?.join(format!("{file}.safetensors"));
        Some(Self::read(&path).unwrap_or_else(|e| panic!("{e}")))
    }

    /// Read one safetensors file of vectors.
    pub fn read(path: &std::path::Path) -> Result<Vectors, String> {
        let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let st =
            SafeTensors::deserialize(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
        let mut tensors = HashMap::new();
        for (name, view) in st.tensors() {
            let raw = view.data();
            let (data, data_f64) = match view.dtype() {
                Dtype::F32 => (
                    raw.chunks_exact(4)
                        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                        .collect(),
                    None,
                ),
                Dtype::F64 => {
                    let v: Vec<f64> = raw
                        .chunks_exact(8)
                        .map(|c| {
                            f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])
                        })
                        .collect();
                    (v.iter().map(|&x| x as f32).collect(), Some(v))
                }
                Dtype::U8 | Dtype::BOOL => (raw.iter().map(|&b| b as f32).collect(), None),
                other => {
                    return Err(format!(
                        "{}: tensor `{name}` has unsupported dtype {other:?}",
                        path.display()
                    ));
                }
            };
            tensors.insert(
                name,
                Recorded {
                    shape: view.shape().to_vec(),
                    data,
                    data_f64,
                },
            );
        }
        Ok(Vectors { tensors })
    }

    pub fn get(&self, name: &str) -> &Recorded {
        self.tensors
            .get(name)
            .unwrap_or_else(|| panic!("no tensor `{name}` in the vectors"))
    }
}

impl Recorded {
    /// Plain f32 values of shape `[len]` (for comparing two computations).
    pub fn flat(data: Vec<f32>) -> Recorded {
        Recorded {
            shape: vec![data.len()],
            data,
            data_f64: None,
        }
    }

    /// As a rank-`D` tensor on `device`; the error names both ranks.
    pub fn try_tensor<const D: usize>(
        &self,
        device: &burn::tensor::Device,
    ) -> Result<burn::tensor::Tensor<D>, String> {
        let shape: [usize; D] = self
            .shape
            .clone()
            .try_into()
            .map_err(|s| format!("expected rank {D}, found shape {s:?}"))?;
        Ok(burn::tensor::Tensor::from_data(
            burn::tensor::TensorData::new(self.data.clone(), shape),
            device,
        ))
    }

    /// The mean over `axis` (that axis removed from the shape), in f64.
    pub fn mean_over_axis(&self, axis: usize) -> Recorded {
        let outer: usize = self.shape[..axis].iter().product();
        let n = self.shape[axis];
        let inner: usize = self.shape[axis + 1..].iter().product();
        let mut data = vec![0f32; outer * inner];
        for o in 0..outer {
            for i in 0..inner {
                let sum: f64 = (0..n)
                    .map(|k| self.data[(o * n + k) * inner + i] as f64)
                    .sum();
                data[o * inner + i] = (sum / n.max(1) as f64) as f32;
            }
        }
        let mut shape = self.shape.clone();
        shape.remove(axis);
        Recorded {
            shape,
            data,
            data_f64: None,
        }
    }
}

/// A tensor's values as host f32 (converting other float types).
pub fn host_f32<const D: usize>(t: burn::tensor::Tensor<D>) -> Result<Vec<f32>, String> {
    t.try_into_data()
        .map_err(|e| format!("{e:?}"))?
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| format!("{e:?}"))
}

/// The README's comparison: (max|a-b|, max|a-b| / max|b|, index of the
/// worst element). NaN counts as infinitely wrong.
pub fn compare(got: &[f32], expected: &[f32]) -> (f32, f32, usize) {
    let scale = expected.iter().fold(0f32, |m, v| m.max(v.abs()));
    let mut worst = (0usize, 0f32);
    for (i, (a, b)) in got.iter().zip(expected).enumerate() {
        let d = (a - b).abs();
        let d = if d.is_nan() { f32::INFINITY } else { d };
        if d > worst.1 {
            worst = (i, d);
        }
    }
    (worst.1, worst.1 / scale.max(f32::MIN_POSITIVE), worst.0)
}

/// Compare as the parity README says: `max|a-b| <= tol * max|b|`. On
/// failure the message names the worst element (index, expected, got).
pub fn check(name: &str, got: &[f32], expected: &Recorded, tol: f32) {
    assert_eq!(
        got.len(),
        expected.data.len(),
        "{name}: {} values, expected {} (shape {:?})",
        got.len(),
        expected.data.len(),
        expected.shape
    );
    let scale = expected.data.iter().fold(0f32, |m, v| m.max(v.abs()));
    let mut worst = (0usize, 0f32);
    for (i, (a, b)) in got.iter().zip(&expected.data).enumerate() {
        let d = (a - b).abs();
        #[allow(clippy::neg_cmp_op_on_partial_ord)] // NaN counts as the worst
        if !(d <= worst.1) {
            worst = (i, if d.is_nan() { f32::INFINITY } else { d });
        }
    }
    let rel = worst.1 / scale.max(f32::MIN_POSITIVE);
    eprintln!(
        "parity {name}: max_abs_err {:.3e}, relative to max|ref| {:.3e} (tol {tol:.0e})",
        worst.1, rel
    );
    assert!(
        rel <= tol,
        "{name}: max|a-b| = {:.3e} is {rel:.3e} of max|ref| = {scale:.3e} (tol {tol:.0e}); worst at flat index {} (shape {:?}): expected {}, got {}",
        worst.1,
        worst.0,
        expected.shape,
        expected.data[worst.0],
        got[worst.0]
    );
}
