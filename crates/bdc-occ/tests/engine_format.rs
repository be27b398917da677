//! The deploy file: a lowered fixture network survives the round trip unchanged; truncated,
//! corrupted and wrong-version files are refused with clear errors; and random mutations of
//! the payload (past the checksum) never panic the parser.
#[path = "../../../test-support/scratch.rs"]
mod scratch;
use bdc_engine::format::{self, FormatError};
use bdc_nn::burn::tensor::Device;
use bdc_nn::net::{BevDetOcc, NetConfig};
use bdc_nn::state_dict::{LoadMode, StateDict};
use scratch::scratch;
use std::path::PathBuf;

fn fixtures_dir() -> PathBuf {
    bdc_nn::fixtures_root()
}

fn lowered(name: &str) -> bdc_engine::net::Network {
    let dir = fixtures_dir();
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join(format!("{name}.json"))).unwrap()).unwrap();
    let cfg = NetConfig::from_fixture_args(json.get("args").unwrap()).unwrap();
    let device = Device::flex();
    let weights = StateDict::from_pth_key(&dir.join(format!("{name}.pth")), Some("state_dict")).unwrap();
    let (net, _) = bdc_nn::state_dict::load(BevDetOcc::new(&cfg.model, &device).unwrap(), &weights, LoadMode::Strict, &device).unwrap();
    bdc_occ::lower::network(&net).unwrap()
}

#[test]
fn round_trip_and_refusals() {
    for name in ["net_bdc_t", "net_fp_flashocc"] {
        let net = lowered(name);
        let bytes = format::to_bytes(&net, "meta text");
        let (back, meta) = format::from_bytes(&bytes).unwrap();
        assert_eq!(meta, "meta text");
        assert!(back == net, "{name}: the network changed in the round trip");
    }
    let bytes = format::to_bytes(&lowered("net_bdc_t"), "m");
    // Truncated anywhere: refused.
    for cut in [0, 7, 20, 40, bytes.len() / 2, bytes.len() - 1] {
        let err = format::from_bytes(&bytes[..cut]).unwrap_err();
        assert!(matches!(err, FormatError::Truncated(_) | FormatError::Magic), "cut at {cut}: {err}");
    }
    // One flipped bit in the payload: the checksum catches it.
    let mut bad = bytes.clone();
    bad[bytes.len() / 3] ^= 0x10;
    assert!(matches!(format::from_bytes(&bad).unwrap_err(), FormatError::Checksum { .. }));
    // A future version is refused; a version-1 file (before the model-kind byte) still loads.
    let mut v3 = bytes.clone();
    v3[8] = 3;
    let err = format::from_bytes(&v3).unwrap_err();
    assert!(err.to_string().contains("version 3"), "{err}");
    let (net, meta) = format::from_bytes(&bytes).unwrap();
    let v1 = format::to_bytes_version1(&net, &meta);
    assert_eq!(u32::from_le_bytes(v1[8..12].try_into().unwrap()), 1);
    assert!(format::from_bytes(&v1).unwrap() == (net, meta), "a version-1 file reads as before");
    let mut m = bytes.clone();
    m[0] = b'X';
    assert!(matches!(format::from_bytes(&m).unwrap_err(), FormatError::Magic));
    // Files on disk: saved atomically, loaded back; a missing file names its path.
    let dir = scratch("format");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("model.bdc");
    format::save(&lowered("net_bdc_b"), "x", &path).unwrap();
    assert!(format::load(&path).is_ok());
    assert!(!dir.join("model.bdc.tmp").exists());
    let err = format::load(&dir.join("missing.bdc")).unwrap_err();
    assert!(err.to_string().contains("missing.bdc"), "{err}");
}

#[test]
fn random_mutations_of_the_payload_never_panic() {
    mutate_and_parse(&format::to_bytes(&lowered("net_bdc_t"), "meta"));
}

/// The same for a 4D-stereo deploy file (the fixture's BDC-T-4D, lowered).
#[test]
fn random_mutations_of_a_4d_payload_never_panic() {
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(bdc_nn::fixtures_4d_root().join("net4d_bdc_t.json")).unwrap()).unwrap();
    let cfg = NetConfig::from_fixture_args(&json["args"]).unwrap();
    let net = bdc_nn::net::BevStereo4DOcc::new(&cfg.model, &bdc_nn::burn::tensor::Device::flex()).unwrap();
    let engine = bdc_occ::lower::stereo_network(&net).unwrap();
    let bytes = format::model_to_bytes(format::ModelRef::Stereo(&engine), "meta");
    assert!(matches!(format::model_from_bytes(&bytes).unwrap().0, format::Model::Stereo(ref e) if *e == engine));
    mutate_and_parse(&bytes);
}

fn mutate_and_parse(bytes: &[u8]) {
    let payload = &bytes[32..];
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let (mut ok, mut refused) = (0, 0);
    for round in 0..400 {
        let mut p = payload.to_vec();
        match round % 4 {
            // Overwrite a few bytes with random values.
            0 | 1 => {
                for _ in 0..1 + next() % 4 {
                    let i = (next() as usize) % p.len();
                    p[i] = next() as u8;
                }
            }
            // Set a whole 8-byte field to a huge or small number (lengths, shapes, tags).
            2 => {
                let i = (next() as usize) % (p.len() - 8);
                let v = [u64::MAX, 0, 1, 1 << 40, next() % 1024][(next() % 5) as usize];
                p[i..i + 8].copy_from_slice(&v.to_le_bytes());
            }
            // Truncate or extend.
            _ => {
                let n = (next() as usize) % p.len();
                if next() % 2 == 0 {
                    p.truncate(n);
                } else {
                    p.extend(std::iter::repeat_n(0u8, n % 100 + 1));
                }
            }
        }
        match std::panic::catch_unwind(|| format::parse_model_payload(&p, format::VERSION).map(|_| ())) {
            Ok(Ok(())) => ok += 1,
            Ok(Err(e)) => {
                assert!(!e.to_string().is_empty());
                refused += 1;
            }
            Err(_) => panic!("mutation round {round} panicked the parser"),
        }
    }
    // Most mutations land in tensor data (still parses); the structural ones are refused.
    assert!(refused > 20 && ok > 20, "ok {ok}, refused {refused}");
}

/// The fixture network as a deploy file whose metadata is its config (as `export` writes it).
fn deploy_bytes(name: &str) -> Vec<u8> {
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(bdc_nn::fixtures_root().join(format!("{name}.json"))).unwrap()).unwrap();
    let cfg = NetConfig::from_fixture_args(json.get("args").unwrap()).unwrap();
    format::to_bytes(&lowered(name), &toml::to_string(&cfg).unwrap())
}

/// Rewrites the header's checksum so that a mutated payload passes the CRC.
fn reseal(bytes: &mut [u8]) {
    let crc = crc32fast::hash(&bytes[32..]);
    bytes[12..16].copy_from_slice(&crc.to_le_bytes());
}

/// Runs a deploy file on zero images with an empty pooling plan: every layer executes.
fn run(bytes: &[u8]) -> Result<(), String> {
    let d = bdc_occ::deploy::Deployed::from_bytes(bytes).map_err(|e| format!("{e:#}"))?;
    let [h, w] = d.network.input_size;
    let vt = &d.network.view_transformer;
    let plan = bdc_engine::net::PoolPlan::from_indices(vt.grid.iter().product(), vt.depth_bins, 1, &[], &[]);
    d.run(bdc_engine::Isa::best(), &vec![0.0; 6 * 3 * h * w], &plan).map(|_| ()).map_err(|e| format!("{e:#}"))
}

/// Corruptions that keep a valid checksum (a hand-edited or maliciously crafted file): the
/// size and shape fields of the tensor headers and the embedded config, changed in turn. Each
/// file is refused with a clear error or runs; none reaches a kernel with parts that do not
/// fit (the layers are checked against each other before anything runs).
#[test]
fn checksum_valid_mutations_of_headers_and_metadata_are_refused_or_run() {
    let bytes = deploy_bytes("net_bdc_t");
    run(&bytes).expect("the unmodified file runs");
    let meta_len = u64::from_le_bytes(bytes[32..40].try_into().unwrap()) as usize;
    let body = 40 + meta_len;
    // Header fields: 8-byte little-endian values that look like sizes, shapes or counts.
    let fields: Vec<usize> =
        (body..bytes.len() - 8).filter(|&p| (1..=1 << 16).contains(&u64::from_le_bytes(bytes[p..p + 8].try_into().unwrap()))).collect();
    assert!(fields.len() > 100, "only {} header-like fields", fields.len());
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let (mut ran, mut refused, mut at_run_time) = (0, 0, Vec::new());
    for round in 0..300 {
        let mut b = bytes.clone();
        let p = fields[(next() % fields.len() as u64) as usize];
        let v = u64::from_le_bytes(b[p..p + 8].try_into().unwrap());
        let new = [v + 1, v - 1, 0, 2 * v, v / 2, 1 << 20, 3][(next() % 7) as usize];
        b[p..p + 8].copy_from_slice(&new.to_le_bytes());
        reseal(&mut b);
        match std::panic::catch_unwind(|| run(&b)) {
            Err(_) => panic!("round {round}: changing the field at {p} from {v} to {new} panicked"),
            Ok(Ok(())) => ran += 1,
            Ok(Err(e)) => {
                if e.contains("do not fit together") && bdc_occ::deploy::Deployed::from_bytes(&b).is_ok() {
                    at_run_time.push(format!("field at {p}: {v} -> {new}: {e}"));
                }
                refused += 1;
            }
        }
    }
    assert!(at_run_time.is_empty(), "files that passed the load checks failed inside the network:\n{}", at_run_time.join("\n"));
    assert!(refused > 50, "ran {ran}, refused {refused}");
    // The embedded config, edited: digits changed in place, the grid changed. The network and
    // its config must agree, so a changed grid is refused rather than run on the wrong cells.
    let meta = String::from_utf8(bytes[40..body].to_vec()).unwrap();
    let digits: Vec<usize> = meta.char_indices().filter(|(_, c)| c.is_ascii_digit()).map(|(i, _)| i).collect();
    for round in 0..200 {
        let mut b = bytes.clone();
        let i = digits[(next() % digits.len() as u64) as usize];
        let d = b'0' + ((b[40 + i] - b'0' + 1 + (next() % 9) as u8) % 10);
        b[40 + i] = d;
        reseal(&mut b);
        let r = std::panic::catch_unwind(|| run(&b)).unwrap_or_else(|_| panic!("metadata round {round} panicked"));
        if let Err(e) = r {
            assert!(!e.is_empty());
        }
    }
    let grid = meta.find("x = [-40.0, 40.0, 2.0]").expect("the fixture grid");
    let mut b = bytes.clone();
    b[40 + grid..40 + grid + 22].copy_from_slice(b"x = [-20.0, 20.0, 1.0]");
    reseal(&mut b);
    let e = run(&b).unwrap_err();
    assert!(e.contains("disagree"), "{e}");
}

/// The load-time shape check accepts every network we ship: each config at the fixtures'
/// reduced geometry (as `networks.rs` builds them), lowered with fresh weights.
#[test]
fn every_shipped_network_passes_the_shape_check() {
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(bdc_nn::fixtures_root().join("net_bdc_t.json")).unwrap()).unwrap();
    let reduced = NetConfig::from_fixture_args(&json["args"]).unwrap();
    let device = Device::flex();
    let mut checked = 0;
    for entry in std::fs::read_dir(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs")).unwrap() {
        let path = entry.unwrap().path();
        let full = NetConfig::from_file(&path).unwrap();
        // BEVDet-Occ's 3D parts do not fit the fixture's 2D network (and are not lowered yet).
        if full.model.is_voxel() {
            continue;
        }
        let m = bdc_occ::fixtures::with_parts_of(&reduced.model, &full.model);
        let net = BevDetOcc::new(&m, &device).unwrap();
        let Ok(lowered) = bdc_occ::lower::network(&net) else {
            assert!(m.img_backbone.kind != "ResNet", "{}: only BDC-S's binary backbone is not lowered", path.display());
            continue;
        };
        lowered.check_shapes().unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        checked += 1;
    }
    assert!(checked >= 12, "{checked} networks checked");
}

/// The deployment path (`Deployed::run` → `Network::logits`: each camera made when its turn
/// comes, every intermediate freed early, the binary-weight 1×1s held as bit planes) gives
/// the agreement path's logits (`Network::forward`, every intermediate kept) bit for bit, on
/// every ISA path this CPU has, for the binary and the float network; and the image neck on
/// all cameras at once gives what it gives camera by camera.
#[test]
fn the_deployment_path_gives_the_agreement_paths_logits() {
    for name in ["net_bdc_t", "net_fp_flashocc"] {
        let d = bdc_occ::deploy::Deployed::from_bytes(&deploy_bytes(name)).unwrap();
        let [h, w] = d.network.input_size;
        let plan = d.plan(&bdc_occ::bench::rig(1, [h, w])).unwrap();
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let imgs: Vec<f32> = (0..6 * 3 * h * w)
            .map(|_| {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (state >> 40) as f32 / (1u64 << 23) as f32 - 1.0
            })
            .collect();
        let x = bdc_engine::Tensor::from_nchw(6, 3, h, w, &imgs);
        for isa in bdc_engine::Isa::available() {
            let deployed = d.run(isa, &imgs, &plan).unwrap();
            let out = d.network.forward(isa, &x, &plan, 1);
            // The image neck runs on all six cameras at once: the same values as camera by camera.
            let plane = 3 * h * w;
            let net = &d.network;
            let mut one_by_one = Vec::new();
            for i in 0..6 {
                let img = bdc_engine::Tensor::from_nchw(1, 3, h, w, &imgs[i * plane..(i + 1) * plane]);
                one_by_one.extend(net.img_neck.forward(isa, &net.img_backbone.forward(isa, &img)).data);
            }
            assert_eq!((out.neck.n, out.neck.data.len()), (6, one_by_one.len()));
            assert!(
                bits_equal(&out.neck.data, &one_by_one),
                "{name} on {}: the batched image neck differs from camera by camera",
                isa.name()
            );
            // Any choice of output stages, early ones (one camera at a time) included.
            let mut backbone = net.img_backbone.clone();
            for indices in [vec![0, 1, 3], vec![1], vec![2, 3], vec![0]] {
                backbone.out_indices = indices.clone();
                let camera = |i: usize| bdc_engine::Tensor::from_nchw(1, 3, h, w, &imgs[i * plane..(i + 1) * plane]);
                let batched = backbone.forward_images(isa, 6, &camera);
                let mut each: Vec<Vec<f32>> = vec![Vec::new(); indices.len()];
                for i in 0..6 {
                    for (acc, t) in each.iter_mut().zip(backbone.forward(isa, &camera(i))) {
                        acc.extend(t.data);
                    }
                }
                assert_eq!(batched.len(), indices.len());
                for (b, e) in batched.iter().zip(&each) {
                    assert!(b.n == 6 && bits_equal(&b.data, e), "{name} on {}: stages {indices:?} differ batched", isa.name());
                }
            }
            let kept = out.logits;
            assert_eq!(deployed.len(), kept.len());
            let differ = deployed.iter().zip(&kept).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
            assert_eq!(differ, 0, "{name} on {}: {differ} logits differ", isa.name());
        }
    }
}

fn bits_equal(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}
