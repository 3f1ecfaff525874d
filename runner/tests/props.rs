//! A property test over `cbem-run infer`'s numeric options: whatever value any of them takes —
//! zero, one, huge, negative, non-numeric, NaN, infinite, or a random draw — the run ends with
//! exit code 0 (done) or 1 (one `error:` line), never a panic, a signal or a file left behind.

mod common;

use common::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Values every integer option is tried with.
const INTS: &[&str] = &[
    "0",
    "1",
    "2",
    "7",
    "31",
    "32",
    "33",
    "255",
    "4096",
    "65535",
    "4294967295",
    "18446744073709551615",
    "18446744073709551616",
    "-1",
    "1.5",
    "abc",
    "",
];

/// Values every float option is tried with.
const FLOATS: &[&str] = &[
    "0", "-0", "1e-30", "-1e30", "1e30", "3.4e38", "NaN", "inf", "-inf", "8", "-8", "x",
];

/// The options and which kind of value each takes.
const OPTIONS: &[(&str, bool)] = &[
    ("--tile", true),
    ("--margin", true),
    ("--wmf-radius", true),
    ("--threads", true),
    ("--min-disp", false),
    ("--max-disp", false),
    ("--wmf-sigma", false),
];

fn check(
    args: &[String],
    dir: &std::path::Path,
    out: &std::path::Path,
    failures: &mut Vec<String>,
) {
    let o = cbem_run(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let err = String::from_utf8_lossy(&o.stderr);
    let errors = err.lines().filter(|l| !l.starts_with("warning: ")).count();
    let fine = match o.status.code() {
        Some(0) => out.exists(),
        Some(1) => errors == 1 && err.lines().any(|l| l.starts_with("error: ")),
        _ => false,
    };
    if !fine || err.contains("panicked") || !temp_files(dir).is_empty() {
        failures.push(format!("{:?}: {:?} {err}", &args[4..], o.status));
    }
    let _ = std::fs::remove_file(out);
}

#[test]
fn no_numeric_option_value_panics_or_leaves_files() {
    let d = tempfile::tempdir().unwrap();
    let (w, h) = (48u32, 40u32);
    let l = d.path().join("l.tif");
    let r = d.path().join("r.tif");
    std::fs::write(
        &l,
        tiff8(
            w,
            h,
            1,
            1,
            &texture(w as usize, h as usize, 0),
            vec![],
            None,
        ),
    )
    .unwrap();
    std::fs::write(
        &r,
        tiff8(
            w,
            h,
            1,
            1,
            &texture(w as usize, h as usize, 2),
            vec![],
            None,
        ),
    )
    .unwrap();
    let out = d.path().join("d.tif");
    let mut failures = Vec::new();
    // every option through its whole list of values, the others at their defaults
    for &(opt, int) in OPTIONS {
        for v in if int { INTS } else { FLOATS } {
            // a hopeless thread count is capped, a huge tile is the whole scene: all quick
            let args = infer_args(&l, &r, &out, &[opt, v]);
            check(&args, d.path(), &out, &mut failures);
        }
    }
    // and random combinations of all of them at once
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for _ in 0..40 {
        let mut extra: Vec<String> = Vec::new();
        for &(opt, int) in OPTIONS {
            if rng.random_bool(0.6) {
                let v = if rng.random_bool(0.5) {
                    let list = if int { INTS } else { FLOATS };
                    list[rng.random_range(0..list.len())].to_string()
                } else if int {
                    rng.random_range(0..600u32).to_string()
                } else {
                    format!("{:.2}", rng.random_range(-80.0..80.0f32))
                };
                extra.push(opt.into());
                extra.push(v);
            }
        }
        let refs: Vec<&str> = extra.iter().map(String::as_str).collect();
        check(
            &infer_args(&l, &r, &out, &refs),
            d.path(),
            &out,
            &mut failures,
        );
    }
    assert!(
        failures.is_empty(),
        "{} runs broke the contract:\n{}",
        failures.len(),
        failures.join("\n")
    );
}
