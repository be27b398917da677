//! The deploy file: a lowered fixture network survives the round trip unchanged; truncated,
//! corrupted and wrong-version files are refused with clear errors; and random mutations of
//! the payload (past the checksum) never panic the parser.
use bdc_engine::format::{self, FormatError};
use bdc_nn::burn::tensor::Device;
use bdc_nn::net::{BevDetOcc, NetConfig};
use bdc_nn::state_dict::{LoadMode, StateDict};
use std::path::PathBuf;

fn fixtures_dir() -> PathBuf {
    std::env::var("BDC_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|_| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures"))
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
    // Another version, another magic.
    let mut v2 = bytes.clone();
    v2[8] = 2;
    let err = format::from_bytes(&v2).unwrap_err();
    assert!(err.to_string().contains("version 2"), "{err}");
    let mut m = bytes.clone();
    m[0] = b'X';
    assert!(matches!(format::from_bytes(&m).unwrap_err(), FormatError::Magic));
    // Files on disk: saved atomically, loaded back; a missing file names its path.
    let dir = std::env::temp_dir().join(format!("bdc-format-{}", std::process::id()));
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
    let bytes = format::to_bytes(&lowered("net_bdc_t"), "meta");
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
        match std::panic::catch_unwind(|| format::parse_payload(&p).map(|_| ())) {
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
