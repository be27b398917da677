//! Occ3D-nuScenes ground truth, `gts/<scene>/<token>/labels.npz` (spec §4): `semantics`,
//! `mask_lidar`, `mask_camera`, uint8 arrays of shape (X, Y, Z) = (200, 200, 16), axes [x][y][z],
//! class 17 = free. Reading checks names, dtypes and shapes and names the file on any problem;
//! Fortran-ordered arrays are rearranged into C order.
use crate::error::{DataError, Result};
use std::path::Path;

pub const NUM_CLASSES: usize = 18;
pub const FREE: u8 = 17;
/// The most voxels a labels file may hold when no shape is expected (Occ3D has 640 000; this
/// bound stops a corrupt header from asking for gigabytes).
pub const MAX_VOXELS: usize = 1 << 26;

/// A Fortran-ordered (column-major) array of `shape` rearranged into C order.
fn fortran_to_c(values: &[u8], shape: &[usize]) -> Vec<u8> {
    let mut out = vec![0u8; values.len()];
    let nd = shape.len();
    let mut idx = vec![0usize; nd];
    for (c, slot) in out.iter_mut().enumerate() {
        // C-order multi-index of `c`, then its Fortran offset.
        let mut rem = c;
        for d in (0..nd).rev() {
            idx[d] = rem % shape[d];
            rem /= shape[d];
        }
        let mut f = 0;
        for d in (0..nd).rev() {
            f = f * shape[d] + idx[d];
        }
        *slot = values[f];
    }
    out
}

/// Class names in index order (spec §4).
pub const CLASS_NAMES: [&str; NUM_CLASSES] = [
    "others",
    "barrier",
    "bicycle",
    "bus",
    "car",
    "construction_vehicle",
    "motorcycle",
    "pedestrian",
    "traffic_cone",
    "trailer",
    "truck",
    "driveable_surface",
    "other_flat",
    "sidewalk",
    "terrain",
    "manmade",
    "vegetation",
    "free",
];

fn open_npz(path: &Path) -> Result<crate::npz::Archive> {
    if !path.is_file() {
        return Err(DataError::Labels { path: path.to_path_buf(), reason: "file not found".into() });
    }
    crate::npz::open(path).map_err(|source| DataError::LabelsRead {
        path: path.to_path_buf(),
        what: "not a readable npz archive".into(),
        source,
    })
}

/// One uint8 (or bool) array of an npz archive, in C order, with its shape; at most
/// `expected`'s voxels (or [`MAX_VOXELS`]) before anything is allocated.
fn read_u8_array(npz: &mut crate::npz::Archive, path: &Path, name: &str, expected: Option<[usize; 3]>) -> Result<(Vec<usize>, Vec<u8>)> {
    let bad = |reason: String| DataError::Labels { path: path.to_path_buf(), reason };
    let unreadable = |what: String| move |source: std::io::Error| DataError::LabelsRead { path: path.to_path_buf(), what, source };
    let limit = expected.map_or(MAX_VOXELS, |e| e.iter().product());
    // The values, one byte each (uint8 or bool), and a header of at most 64 KiB.
    let bytes = crate::npz::member(npz, name, limit as u64 + 65536)
        .map_err(unreadable(format!("array `{name}` is unreadable")))?
        .ok_or_else(|| bad(format!("array `{name}` is missing")))?;
    let arr = npyz::NpyFile::new(&bytes[..]).map_err(unreadable(format!("array `{name}` is not a .npy array")))?;
    let shape: Vec<usize> = arr.shape().iter().map(|&v| v as usize).collect();
    let dtype = arr.dtype().descr().trim_matches(|c| c == '\'' || c == '"').to_string();
    let n = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .filter(|&n| n <= limit)
        .ok_or_else(|| bad(format!("array `{name}` has shape {shape:?}, more than the {limit} voxels expected")))?;
    let fortran = arr.order() == npyz::Order::Fortran;
    let values: Vec<u8> = if dtype.ends_with("u1") {
        arr.into_vec::<u8>().map_err(unreadable(format!("array `{name}` is truncated")))?
    } else if dtype.ends_with("b1") {
        arr.into_vec::<bool>().map_err(unreadable(format!("array `{name}` is truncated")))?.into_iter().map(u8::from).collect()
    } else {
        return Err(bad(format!("array `{name}` has dtype {dtype}, expected uint8")));
    };
    if values.len() != n {
        return Err(bad(format!("array `{name}` holds {} values for shape {shape:?}", values.len())));
    }
    // `np.asfortranarray` data (fortran_order: True) is rearranged, not misread.
    let values = if fortran && shape.len() > 1 { fortran_to_c(&values, &shape) } else { values };
    Ok((shape, values))
}

/// The `semantics` array of a prediction file (`<token>/pred.npz`, as `eval --save-predictions`
/// writes it or any other tool with an (X, Y, Z) uint8 `semantics`): shape `expected`, classes
/// 0..17. The masks a labels file carries are not required.
pub fn load_semantics(path: &Path, expected: [usize; 3]) -> Result<Vec<u8>> {
    let bad = |reason: String| DataError::Labels { path: path.to_path_buf(), reason };
    let mut npz = open_npz(path)?;
    let (shape, semantics) = read_u8_array(&mut npz, path, "semantics", Some(expected))?;
    if shape != expected {
        return Err(bad(format!("`semantics` has shape {shape:?}, the labels have {expected:?}")));
    }
    if let Some(v) = semantics.iter().find(|&&v| v as usize >= NUM_CLASSES) {
        return Err(bad(format!("semantics holds class {v}, classes are 0..17")));
    }
    Ok(semantics)
}

#[derive(Debug, Clone, PartialEq)]
pub struct Occ3dLabels {
    pub dims: [usize; 3],
    pub semantics: Vec<u8>,
    pub mask_lidar: Vec<u8>,
    pub mask_camera: Vec<u8>,
}

impl Occ3dLabels {
    pub fn index(&self, x: usize, y: usize, z: usize) -> usize {
        (x * self.dims[1] + y) * self.dims[2] + z
    }

    /// Reads and validates a `labels.npz`. `expected` (X, Y, Z) is checked when given.
    pub fn load(path: &Path, expected: Option<[usize; 3]>) -> Result<Self> {
        let bad = |reason: String| DataError::Labels { path: path.to_path_buf(), reason };
        let mut npz = open_npz(path)?;
        let mut read = |name: &str| read_u8_array(&mut npz, path, name, expected);
        let (shape, semantics) = read("semantics")?;
        let (shape_l, mask_lidar) = read("mask_lidar")?;
        let (shape_c, mask_camera) = read("mask_camera")?;
        if shape.len() != 3 || shape_l != shape || shape_c != shape {
            return Err(bad(format!(
                "shapes disagree or are not 3-D: semantics {shape:?}, mask_lidar {shape_l:?}, mask_camera {shape_c:?}"
            )));
        }
        let dims = [shape[0], shape[1], shape[2]];
        if let Some(e) = expected {
            if e != dims {
                return Err(bad(format!("shape {dims:?}, the config expects {e:?}")));
            }
        }
        if let Some(v) = semantics.iter().find(|&&v| v as usize >= NUM_CLASSES) {
            return Err(bad(format!("semantics holds class {v}, classes are 0..17")));
        }
        Ok(Self { dims, semantics, mask_lidar, mask_camera })
    }

    /// Writes a `labels.npz` (deflate-compressed, like `np.savez_compressed`) through a temporary
    /// file and a rename.
    pub fn save(&self, path: &Path) -> Result<()> {
        let err = |source: std::io::Error| DataError::Io { path: path.to_path_buf(), source };
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(err)?;
        }
        let tmp = path.with_extension("npz.tmp");
        let shape: Vec<u64> = self.dims.iter().map(|&d| d as u64).collect();
        crate::npz::write_u8(
            &tmp,
            &[("semantics", &shape, &self.semantics), ("mask_lidar", &shape, &self.mask_lidar), ("mask_camera", &shape, &self.mask_camera)],
        )
        .map_err(err)?;
        std::fs::rename(&tmp, path).map_err(err)
    }
}
