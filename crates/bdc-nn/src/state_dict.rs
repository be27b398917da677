//! State dicts by the authors' key names: read from PyTorch `.pth` (zip, possibly nested under
//! `state_dict`, as mmcv and EMA checkpoints are, spec §5) or safetensors, applied to a module by
//! walking its tree (field names and `Vec` indices *are* the keys), collected back, and saved
//! as safetensors atomically.
use crate::error::{NnError, Result};
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor, TensorData};
use burn_store::pytorch_reader::{DType as PtDType, PytorchReader};
use std::collections::BTreeMap;
use std::path::Path;

/// One stored tensor, kept as f32 values (integers converted exactly while below 2^24).
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
    /// True when the file stored an integer tensor (`num_batches_tracked`).
    pub integer: bool,
}

/// Name → tensor, ordered by name.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StateDict {
    pub entries: BTreeMap<String, Entry>,
}

fn read_err(path: &Path, source: impl Into<crate::error::BoxError>) -> NnError {
    NnError::Read { path: path.display().to_string(), source: source.into() }
}

fn malformed(path: &Path, reason: impl Into<String>) -> NnError {
    NnError::Malformed { path: path.display().to_string(), reason: reason.into() }
}

/// Converts raw little-endian bytes of a PyTorch tensor to f32.
fn bytes_to_f32(bytes: &[u8], dtype: PtDType) -> Option<Vec<f32>> {
    let n = dtype.size();
    if !bytes.len().is_multiple_of(n) {
        return None;
    }
    let chunks = bytes.chunks_exact(n);
    Some(match dtype {
        PtDType::F32 => chunks.map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect(),
        PtDType::F64 => chunks.map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32).collect(),
        PtDType::I64 => chunks.map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f32).collect(),
        PtDType::I32 => chunks.map(|c| i32::from_le_bytes(c.try_into().unwrap()) as f32).collect(),
        PtDType::U8 | PtDType::Bool => chunks.map(|c| c[0] as f32).collect(),
        PtDType::I8 => chunks.map(|c| c[0] as i8 as f32).collect(),
        _ => return None,
    })
}

impl StateDict {
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn get(&self, key: &str) -> Option<&Entry> {
        self.entries.get(key)
    }

    pub fn insert(&mut self, key: impl Into<String>, shape: Vec<usize>, values: Vec<f32>) {
        self.entries.insert(key.into(), Entry { shape, values, integer: false });
    }

    /// The entries under `prefix.` with the prefix removed (one part of a whole network).
    pub fn sub(&self, prefix: &str) -> StateDict {
        let p = format!("{prefix}.");
        let entries = self.entries.iter().filter_map(|(k, e)| Some((k.strip_prefix(p.as_str())?.to_string(), e.clone()))).collect();
        StateDict { entries }
    }

    /// Reads the dict under `top_level_key` of a `.pth` file (`None`: the whole file, nested
    /// keys joined with dots).
    pub fn from_pth_key(path: &Path, top_level_key: Option<&str>) -> Result<Self> {
        if !path.is_file() {
            return Err(malformed(path, "no such file"));
        }
        let reader = match top_level_key {
            Some(key) => PytorchReader::with_top_level_key(path, key),
            None => PytorchReader::new(path),
        }
        .map_err(|e| read_err(path, e))?;
        let mut entries = BTreeMap::new();
        for (name, tensor) in reader.tensors() {
            let bytes = tensor.read().map_err(|e| malformed(path, format!("tensor `{name}` cannot be read: {e}")))?;
            let dtype = tensor.dtype();
            if bytes.len() != tensor.byte_len() {
                return Err(malformed(path, format!("tensor `{name}` is truncated")));
            }
            let values =
                bytes_to_f32(&bytes, dtype).ok_or_else(|| malformed(path, format!("tensor `{name}` has unsupported dtype {dtype:?}")))?;
            let integer = !matches!(dtype, PtDType::F32 | PtDType::F64 | PtDType::F16 | PtDType::BF16);
            entries.insert(name.clone(), Entry { shape: tensor.shape().to_vec(), values, integer });
        }
        Ok(Self { entries })
    }

    /// A model's weights from a `.pth`: the `state_dict` entry of an mmcv or EMA checkpoint,
    /// or the file itself when it is a plain state dict. A `module.` prefix on every key (a
    /// checkpoint saved from a DataParallel wrapper) is removed.
    pub fn from_pth(path: &Path) -> Result<Self> {
        Self::from_pth_nested(path).map(Self::without_wrapper_prefix)
    }

    fn without_wrapper_prefix(self) -> Self {
        if !self.entries.is_empty() && self.entries.keys().all(|k| k.starts_with("module.")) {
            let entries = self.entries.into_iter().map(|(k, e)| (k["module.".len()..].to_string(), e)).collect();
            return Self { entries };
        }
        self
    }

    fn from_pth_nested(path: &Path) -> Result<Self> {
        match Self::from_pth_key(path, Some("state_dict")) {
            Ok(sd) if !sd.is_empty() => Ok(sd),
            first => {
                let whole = Self::from_pth_key(path, None);
                match (first, whole) {
                    (_, Ok(sd)) if !sd.is_empty() => Ok(sd),
                    (Err(e), _) => Err(e),
                    (_, Err(e)) => Err(e),
                    (Ok(_), Ok(_)) => Err(malformed(path, "the file holds no tensors")),
                }
            }
        }
    }

    pub fn from_safetensors(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| read_err(path, e))?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| read_err(path, e))?;
        let mut entries = BTreeMap::new();
        for (name, view) in st.tensors() {
            let (dtype, integer) = match view.dtype() {
                safetensors::Dtype::F32 => (PtDType::F32, false),
                safetensors::Dtype::F64 => (PtDType::F64, false),
                safetensors::Dtype::I64 => (PtDType::I64, true),
                safetensors::Dtype::I32 => (PtDType::I32, true),
                other => return Err(malformed(path, format!("tensor `{name}` has unsupported dtype {other:?}"))),
            };
            let values = bytes_to_f32(view.data(), dtype).ok_or_else(|| malformed(path, format!("tensor `{name}` is malformed")))?;
            entries.insert(name.clone(), Entry { shape: view.shape().to_vec(), values, integer });
        }
        Ok(Self { entries })
    }

    /// By extension: `.safetensors`, else PyTorch.
    pub fn from_file(path: &Path) -> Result<Self> {
        match path.extension().and_then(|e| e.to_str()) {
            Some("safetensors") => Self::from_safetensors(path),
            _ => Self::from_pth(path),
        }
    }

    /// The safetensors bytes of this dict. Integer entries are written as int64.
    pub fn to_safetensors_bytes(&self) -> Result<Vec<u8>> {
        let werr = |e: safetensors::SafeTensorError| NnError::Write { path: "(safetensors in memory)".into(), source: e.into() };
        let mut buffers: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
        for (name, e) in &self.entries {
            let (dtype, bytes) = if e.integer {
                (safetensors::Dtype::I64, e.values.iter().flat_map(|v| (*v as i64).to_le_bytes()).collect())
            } else {
                (safetensors::Dtype::F32, e.values.iter().flat_map(|v| v.to_le_bytes()).collect())
            };
            buffers.push((name.clone(), dtype, e.shape.clone(), bytes));
        }
        let views: Vec<(String, safetensors::tensor::TensorView)> = buffers
            .iter()
            .map(|(n, d, s, b)| Ok((n.clone(), safetensors::tensor::TensorView::new(*d, s.clone(), b).map_err(werr)?)))
            .collect::<Result<_>>()?;
        safetensors::serialize(views, None).map_err(werr)
    }

    /// Writes safetensors through a temporary file and a rename, so a crash never leaves a
    /// half-written file under the final name.
    pub fn save_safetensors(&self, path: &Path) -> Result<()> {
        let werr = |e: std::io::Error| NnError::Write { path: path.display().to_string(), source: e.into() };
        let data = self.to_safetensors_bytes()?;
        let tmp = path.with_extension("safetensors.tmp");
        std::fs::write(&tmp, &data).map_err(werr)?;
        std::fs::rename(&tmp, path).map_err(werr)?;
        Ok(())
    }
}

/// Tracks the dotted key path while burn walks a module. Enum variants add no segment, so an
/// enum that holds "conv or BN or RPReLU" inside a `Vec` gives `binary_conv_relu.0.weight`.
#[derive(Default)]
struct PathTracker {
    segments: Vec<Option<String>>,
}

impl PathTracker {
    fn enter(&mut self, name: &str, container: &str) {
        let enum_variant = container.starts_with("Enum:");
        self.segments.push((!enum_variant).then(|| name.to_string()));
    }
    fn exit(&mut self) {
        self.segments.pop();
    }
    fn key(&self) -> String {
        self.segments.iter().flatten().cloned().collect::<Vec<_>>().join(".")
    }
}

/// Shapes as checkpoints store them: BN's `num_batches_tracked` is 0-dim.
fn stored_shape(key: &str, shape: Vec<usize>) -> Vec<usize> {
    if key.ends_with("num_batches_tracked") {
        Vec::new()
    } else {
        shape
    }
}

/// What a walk over the module's leaves reads from each one.
enum Read<'a> {
    Shapes,
    Values,
    Grads(&'a burn::tensor::Gradients),
}

/// One leaf (parameter or buffer) as a walk saw it.
struct Leaf {
    key: String,
    shape: Vec<usize>,
    values: Option<Vec<f32>>,
}

/// Visits every leaf with its key; the single walk behind `module_keys`, `collect` and
/// `collect_grads`.
fn walk<M: Module>(module: &M, read: Read<'_>) -> Vec<Leaf> {
    struct Walker<'a> {
        path: PathTracker,
        read: Read<'a>,
        out: Vec<Leaf>,
    }
    impl ModuleVisitor for Walker<'_> {
        fn enter_module(&mut self, name: &str, container: &str) {
            self.path.enter(name, container)
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.exit()
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let key = self.path.key();
            let host = |t: Tensor<D>| t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap_or_default();
            let (shape, values) = match self.read {
                Read::Shapes => (param.lazy_shape().dims::<D>().to_vec(), None),
                Read::Values => {
                    let t = param.val();
                    (t.dims().to_vec(), Some(host(t)))
                }
                Read::Grads(grads) => match param.val().grad(grads) {
                    Some(g) => (g.dims().to_vec(), Some(host(g))),
                    None => return,
                },
            };
            self.out.push(Leaf { shape: stored_shape(&key, shape), key, values });
        }
    }
    let mut w = Walker { path: PathTracker::default(), read, out: Vec::new() };
    module.visit(&mut w);
    w.out
}

fn into_state_dict(leaves: Vec<Leaf>) -> StateDict {
    let mut sd = StateDict::default();
    for leaf in leaves {
        let integer = leaf.key.ends_with("num_batches_tracked");
        sd.entries.insert(leaf.key, Entry { shape: leaf.shape, values: leaf.values.unwrap_or_default(), integer });
    }
    sd
}

/// The module's key list with shapes (as checkpoints store them), in tree order.
pub fn module_keys<M: Module>(module: &M) -> Vec<(String, Vec<usize>)> {
    walk(module, Read::Shapes).into_iter().map(|l| (l.key, l.shape)).collect()
}

/// Collects every parameter and buffer with its key (values copied to the host).
pub fn collect<M: Module>(module: &M) -> StateDict {
    into_state_dict(walk(module, Read::Values))
}

/// Collects the gradient of every parameter that has one, by key.
pub fn collect_grads<M: Module>(module: &M, grads: &burn::tensor::Gradients) -> StateDict {
    let mut sd = into_state_dict(walk(module, Read::Grads(grads)));
    // Gradients are real-valued even for integer buffers.
    sd.entries.values_mut().for_each(|e| e.integer = false);
    sd
}

/// How strict a load is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LoadMode {
    /// Every key of the module must be present with its shape, and no other key may exist.
    #[default]
    Strict,
    /// Load what matches by name and shape; report the rest (like mmcv's `load_from`).
    MatchingOnly,
}

/// What a load did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LoadReport {
    pub loaded: Vec<String>,
    /// Module keys not in the file.
    pub missing: Vec<(String, Vec<usize>)>,
    /// Keys present with another shape: (key, file shape, module shape).
    pub mismatched: Vec<(String, Vec<usize>, Vec<usize>)>,
    /// File keys the module does not have.
    pub unexpected: Vec<String>,
    /// Keys whose values cannot be weights: (key, what is wrong). Refused in every mode.
    pub invalid: Vec<(String, String)>,
}

/// Why a tensor's values cannot be loaded: a NaN or infinity anywhere, or a negative running
/// variance (BN would take its square root).
fn invalid_values(key: &str, values: &[f32]) -> Option<String> {
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        let n = values.iter().filter(|v| !v.is_finite()).count();
        return Some(format!("{n} non-finite value(s), the first ({}) at flat index {i}", values[i]));
    }
    if key.ends_with("running_var") {
        if let Some(i) = values.iter().position(|&v| v < 0.0) {
            return Some(format!("a negative variance ({}) at index {i}", values[i]));
        }
    }
    None
}

impl LoadReport {
    pub fn summary(&self) -> String {
        format!(
            "{} loaded, {} missing, {} shape-mismatched, {} unexpected, {} invalid",
            self.loaded.len(),
            self.missing.len(),
            self.mismatched.len(),
            self.unexpected.len(),
            self.invalid.len()
        )
    }
}

/// Shapes agree, with the one checkpoint convention we store differently (0-dim counters).
fn shapes_agree(file: &[usize], module: &[usize]) -> bool {
    file == module || (file.iter().product::<usize>() == 1 && module.iter().product::<usize>() == 1 && file.len() <= 1)
}

/// Applies `sd` to `module` on `device`. Loaded parameters keep the module's `require_grad`.
pub fn load<M: Module>(module: M, sd: &StateDict, mode: LoadMode, device: &Device) -> Result<(M, LoadReport)> {
    struct Loader<'a> {
        path: PathTracker,
        sd: &'a StateDict,
        device: Device,
        report: LoadReport,
    }
    impl ModuleMapper for Loader<'_> {
        fn enter_module(&mut self, name: &str, container: &str) {
            self.path.enter(name, container)
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.exit()
        }
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let key = self.path.key();
            let module_shape: Vec<usize> = param.lazy_shape().dims::<D>().to_vec();
            let Some(entry) = self.sd.get(&key) else {
                self.report.missing.push((key.clone(), stored_shape(&key, module_shape)));
                return param;
            };
            if !shapes_agree(&entry.shape, &module_shape) {
                self.report.mismatched.push((key, entry.shape.clone(), stored_shape(&self.path.key(), module_shape)));
                return param;
            }
            if let Some(reason) = invalid_values(&key, &entry.values) {
                self.report.invalid.push((key, reason));
                return param;
            }
            let (id, old, mapper) = param.consume();
            let require_grad = old.is_require_grad();
            let mut t = Tensor::<D>::from_data(TensorData::new(entry.values.clone(), module_shape), &self.device);
            if require_grad {
                t = t.require_grad();
            }
            self.report.loaded.push(key);
            Param::from_mapped_value(id, t, mapper)
        }
    }
    let mut loader = Loader { path: PathTracker::default(), sd, device: device.clone(), report: LoadReport::default() };
    let module = module.map(&mut loader);
    let mut report = loader.report;
    let known: std::collections::HashSet<&str> =
        report.loaded.iter().map(|s| s.as_str()).chain(report.mismatched.iter().map(|m| m.0.as_str())).collect();
    report.unexpected = sd.entries.keys().filter(|k| !known.contains(k.as_str())).cloned().collect();
    if let Some((key, reason)) = report.invalid.first() {
        return Err(NnError::InvalidTensor { key: key.clone(), reason: reason.clone() });
    }
    if mode == LoadMode::Strict {
        if let Some((key, found, expected)) = report.mismatched.first() {
            return Err(NnError::ShapeMismatch { key: key.clone(), found: found.clone(), expected: expected.clone() });
        }
        if let Some((key, expected)) = report.missing.first() {
            return Err(NnError::MissingKey { key: key.clone(), expected: expected.clone() });
        }
        if !report.unexpected.is_empty() {
            return Err(NnError::UnexpectedKeys(report.unexpected.clone()));
        }
    }
    Ok((module, report))
}

/// Gives every parameter an id derived from its key (FNV-1a of the path), so that optimizer
/// state saved by one process finds its parameters again in another (burn draws fresh random
/// ids for every new module).
pub fn with_path_ids<M: Module>(module: M) -> M {
    struct Ids {
        path: PathTracker,
    }
    impl ModuleMapper for Ids {
        fn enter_module(&mut self, name: &str, container: &str) {
            self.path.enter(name, container)
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.exit()
        }
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let mut h: u64 = 0xcbf2_9ce4_8422_2325;
            for b in self.path.key().bytes() {
                h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
            }
            let (_, value, mapper) = param.consume();
            Param::from_mapped_value(burn::module::ParamId::from(h), value, mapper)
        }
    }
    module.map(&mut Ids { path: PathTracker::default() })
}
