//! The fuzz corpora and regression inputs (fuzz/corpus/<target>/, fuzz/regressions/<target>/),
//! replayed through the fuzz targets' own code (fuzz/src/lib.rs, included here) without
//! libFuzzer, so that a regression fails `cargo test` and CI without the instrumented build.
//! `scripts/fuzz replay` replays the same inputs under AddressSanitizer and the allocation bound.

#[allow(dead_code)]
#[path = "../fuzz/src/lib.rs"]
mod posetrack_fuzz;

use std::path::PathBuf;

fn inputs(target: &str) -> Vec<PathBuf> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    let mut out = Vec::new();
    for dir in ["corpus", "regressions"] {
        if let Ok(rd) = std::fs::read_dir(root.join(dir).join(target)) {
            out.extend(
                rd.filter_map(|e| e.ok())
                    .map(|e| e.path())
                    .filter(|p| p.is_file()),
            );
        }
    }
    out.sort();
    out
}

/// Every target's committed inputs run without a panic; the file readers' corpora are not empty.
#[test]
fn every_committed_fuzz_input_replays_without_a_panic() {
    let mut total = 0;
    for (name, run) in posetrack_fuzz::TARGETS {
        let files = inputs(name);
        if ["bvh", "asf", "amc", "session_csv", "session_json"].contains(&name) {
            assert!(!files.is_empty(), "fuzz/corpus/{name} is empty");
        }
        for f in &files {
            let data = std::fs::read(f).unwrap();
            let r = std::panic::catch_unwind(|| run(&data));
            assert!(r.is_ok(), "{name}: {} panicked", f.display());
        }
        total += files.len();
    }
    eprintln!("replayed {total} inputs");
    assert!(total > 0);
}
