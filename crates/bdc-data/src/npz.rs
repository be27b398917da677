//! `.npz` archives (NumPy's `savez` / `savez_compressed`: a zip of `<name>.npy` members) over
//! the project's one zip reader (`zip`, deflate only) and npyz's `.npy` codec.
//!
//! Why not npyz's own `npz` feature: it pulls zip 0.6 with every default codec (zstd and bzip2
//! as C libraries, AES), about a minute of every clean build for archives that only ever hold
//! deflated or stored members (issue 23: what the default binary does not need stays out).
use std::io::{Read, Write};
use std::path::Path;

pub type Archive = zip::ZipArchive<std::io::BufReader<std::fs::File>>;

/// Opens an archive.
pub fn open(path: &Path) -> std::io::Result<Archive> {
    let file = std::fs::File::open(path)?;
    zip::ZipArchive::new(std::io::BufReader::new(file)).map_err(std::io::Error::other)
}

/// The `.npy` bytes of member `name` (without `.npy`), `None` when absent; at most `max_bytes`
/// are read (a member claiming more is an error before anything is allocated for it).
pub fn member(archive: &mut Archive, name: &str, max_bytes: u64) -> std::io::Result<Option<Vec<u8>>> {
    let mut entry = match archive.by_name(&format!("{name}.npy")) {
        Ok(e) => e,
        Err(zip::result::ZipError::FileNotFound) => return Ok(None),
        Err(e) => return Err(std::io::Error::other(e)),
    };
    if entry.size() > max_bytes {
        return Err(std::io::Error::other(format!("the member is {} bytes, more than the {max_bytes} expected", entry.size())));
    }
    let mut bytes = Vec::with_capacity(entry.size() as usize);
    (&mut entry).take(max_bytes + 1).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > max_bytes {
        return Err(std::io::Error::other(format!("the member inflates past the {max_bytes} bytes expected")));
    }
    Ok(Some(bytes))
}

/// Writes `arrays` (name, shape, C-order values) as a deflate-compressed archive, like
/// `np.savez_compressed`.
pub fn write_u8(path: &Path, arrays: &[(&str, &[u64], &[u8])]) -> std::io::Result<()> {
    use npyz::WriterBuilder;
    let file = std::fs::File::create(path)?;
    let mut zip = zip::ZipWriter::new(std::io::BufWriter::new(file));
    let options = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Deflated);
    for (name, shape, data) in arrays {
        let mut bytes = Vec::with_capacity(data.len() + 128);
        {
            let mut w = npyz::WriteOptions::<u8>::new().default_dtype().shape(shape).writer(&mut bytes).begin_nd()?;
            w.extend(data.iter().copied())?;
            w.finish()?;
        }
        zip.start_file(format!("{name}.npy"), options).map_err(std::io::Error::other)?;
        zip.write_all(&bytes)?;
    }
    let mut inner = zip.finish().map_err(std::io::Error::other)?;
    inner.flush()?;
    inner.into_inner().map_err(|e| e.into_error())?.sync_all()
}
