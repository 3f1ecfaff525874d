//! Guards the shipped model folders: they load in the runner, their files match the sha256 values
//! of their model.json, `models/tiny` stays well below a constant-zero prediction on fresh
//! synthetic pairs, and `models/default` and `models/synthetic` give their cards' EPEs on the
//! bundled samples.

use cbem_core::manifest::Manifest;
use cbem_core::metrics::DispStats;
use cbem_core::synth::{domain, generate_pair};
use cbem_runner::ort::Engine;
use cbem_runner::post::Scale;
use std::path::Path;

#[test]
fn shipped_tiny_model_loads_verifies_and_beats_zero() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/tiny");
    let m = Manifest::load(&dir).unwrap();
    m.verify(&dir).unwrap();
    let lib = cbem_runner::ort::locate(None)
        .unwrap_or_else(|e| panic!("{e} (run scripts/setup-ort.sh first)"));
    let env = cbem_runner::ort::init(&lib).unwrap();
    let mut engine = Engine::load(&env, &dir, 2).unwrap();
    let mut cfg = domain("city-a").unwrap();
    cfg.size = 256;
    let (dmin, dmax) = (m.disparity_range.min, m.disparity_range.max);
    let (mut model, mut zero) = (DispStats::default(), DispStats::default());
    for i in 0..3 {
        let p = generate_pair(&cfg, 777, i);
        let l = p.left.intensity(Path::new("left")).unwrap();
        let r = p.right.intensity(Path::new("right")).unwrap();
        let (d, _) = engine.run(&l, &r).unwrap();
        model.accumulate(&d.data, &p.disp.data, dmin, dmax);
        zero.accumulate(&vec![0.0; d.data.len()], &p.disp.data, dmin, dmax);
    }
    eprintln!(
        "shipped tiny: EPE {:.3} vs zero {:.3}",
        model.epe(),
        zero.epe()
    );
    // The model card reports 0.43x of zero on its held-out set (0.31-0.43 on others); 0.6x leaves
    // room for the scene draw while failing for a broken or swapped model (about 1x or worse).
    assert!(
        model.epe() < 0.6 * zero.epe(),
        "EPE {} vs zero {}",
        model.epe(),
        zero.epe()
    );
}

/// A model card's EPEs on the two bundled `samples/city-c` pairs, 2 threads: the graph's output
/// (`cbem-run eval --data samples/city-c --format us3d --scales 1 --wmf-radius 0`); the
/// post-filter with votes weighted by CBEM's score (`... --scales 1`) and with plain votes (`...
/// --scales 1 --no-score-votes`); the runner's default, scales 1 and 1.75 fused by the
/// score-weighted post-filter (`cbem-run eval --data samples/city-c --format us3d`); scales 1
/// and 2 (`... --scales 1,2`); and that with the seeded last stage as the upscaled pass (`...
/// --scales 1,2 --upscaled-pass last`).
struct CardEpe {
    raw: f64,
    filtered: f64,
    filtered_plain: f64,
    fused: f64,
    fused_2x: f64,
    fused_last: f64,
}

/// `models/default`'s card (since stop 34: trained on real pairs and on labelled synthetic
/// pairs full of tall crowns, with a full-resolution refinement).
const DEFAULT_CARD: CardEpe = CardEpe {
    raw: 1.1257,
    filtered: 0.9676,
    filtered_plain: 0.9911,
    fused: 0.8801,
    fused_2x: 0.8953,
    fused_last: 0.8970,
};
/// `models/synthetic`'s card (the default until stop 29, trained on synthetic pairs only).
const SYNTHETIC_CARD: CardEpe = CardEpe {
    raw: 1.1488,
    filtered: 1.0088,
    filtered_plain: 1.0452,
    fused: 0.9379,
    fused_2x: 0.9351,
    fused_last: 0.9252,
};
/// onnxruntime's kernels differ by CPU (AVX2 vs AVX-512 FMA) and thread count at the 1e-5 px
/// level; the card rounds to 1e-3. 0.01 px absorbs both and still catches any change of weights,
/// input normalisation or graph (those move the EPE by 0.05 px or more).
const CARD_MARGIN: f64 = 0.01;

#[test]
fn shipped_default_model_verifies_scores_and_matches_its_card() {
    check_card("default", &DEFAULT_CARD);
}

#[test]
fn shipped_synthetic_model_verifies_scores_and_matches_its_card() {
    check_card("synthetic", &SYNTHETIC_CARD);
}

/// Loads `models/<name>`, checks its files, size and CBEM graph, and its EPEs on the samples
/// against `card`.
fn check_card(name: &str, card: &CardEpe) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = root.join("models").join(name);
    let m = Manifest::load(&dir).unwrap();
    m.verify(&dir).unwrap();
    assert!(m.cbem.is_some(), "models/{name} ships its CBEM graph");
    let size: u64 = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().metadata().unwrap().len())
        .sum();
    assert!(
        size < 25 << 20,
        "models/{name} is {size} bytes (limit 25 MB)"
    );
    let lib = cbem_runner::ort::locate(None)
        .unwrap_or_else(|e| panic!("{e} (run scripts/setup-ort.sh first)"));
    let env = cbem_runner::ort::init(&lib).unwrap();
    let mut engine = Engine::load(&env, &dir, 2).unwrap();
    assert!(engine.has_cbem());
    let scales = cbem_runner::post::ScaleChoice::Auto.resolve(engine.has_cbem());
    assert_eq!(
        scales,
        vec![Scale::ONE, Scale::SEVEN_QUARTERS],
        "the runner's default for a model with CBEM"
    );
    let pairs = cbem_core::dataset::list_pairs(
        &root.join("samples/city-c"),
        cbem_core::dataset::Format::Us3d,
    )
    .unwrap();
    assert_eq!(pairs.len(), 2);
    let (dmin, dmax) = (m.disparity_range.min, m.disparity_range.max);
    let mut st: [DispStats; 6] = Default::default();
    for p in &pairs {
        let s = cbem_core::dataset::load_sample(p).unwrap();
        let gt = s.disp.clone().unwrap();
        for (k, d) in sample_answers(&mut engine, &s).iter().enumerate() {
            st[k].accumulate(&d.data, &gt.data, dmin, dmax);
        }
    }
    let [raw, filtered, plain, fused, fused_2x, last] = st.map(|s| s.epe());
    eprintln!(
        "shipped {name} on samples/city-c: EPE {raw:.4}, post-filtered {filtered:.4} (plain \
         votes {plain:.4}), scales 1 and 1.75 fused {fused:.4}, 1 and 2 {fused_2x:.4} (seeded \
         last-stage 2x pass {last:.4})"
    );
    for (what, got, want) in [
        ("EPE with scales 1 and 1.75 fused", fused, card.fused),
        ("EPE with scales 1 and 2 fused", fused_2x, card.fused_2x),
        (
            "EPE with scales 1 and 2 fused, seeded 2x pass",
            last,
            card.fused_last,
        ),
        (
            "post-filtered EPE with plain votes",
            plain,
            card.filtered_plain,
        ),
        ("post-filtered EPE", filtered, card.filtered),
        ("EPE", raw, card.raw),
    ] {
        assert!(
            (got - want).abs() <= CARD_MARGIN,
            "models/{name}: {what} {got:.4} vs the model card's {want}"
        );
    }
}

/// One sample pair's answers, in [`CardEpe`]'s order: the graph's output, the post-filter with
/// score-weighted and with plain votes, scales 1 + 1.75 fused, 1 + 2 fused, and 1 + 2 with the
/// seeded last-stage pass.
fn sample_answers(
    engine: &mut Engine,
    s: &cbem_core::dataset::StereoSample,
) -> Vec<cbem_core::plane::Plane> {
    let (d, score) = engine.run(&s.left, &s.right).unwrap();
    assert!(score.data.iter().all(|v| (0.0..=1.0).contains(v)));
    let post = cbem_runner::post::WeightedMedian::DEFAULT;
    let plain = cbem_runner::post::WeightedMedian {
        score_votes: false,
        ..post
    };
    let std = cbem_runner::post::median::plane_std(&s.left);
    let p = cbem_runner::post::median::weighted_median(&d, &s.left, plain, std, 2);
    // what the runner does: the pair's CBEM score weights the votes
    let f = cbem_runner::post::lr::filter_pair(
        engine,
        &s.left,
        &s.right,
        d.clone(),
        Some(&score),
        None,
        post,
        2,
        None,
        None,
    )
    .unwrap();
    let mut fuse = |scales: &[Scale], seeded: bool| {
        engine.set_seeded_upscale(seeded).unwrap();
        let m = cbem_runner::post::predict(engine, &s.left, &s.right, None, scales, post, 2, None)
            .unwrap();
        engine.set_seeded_upscale(false).unwrap();
        assert!(m.score.data.iter().all(|v| (0.0..=1.0).contains(v)));
        m
    };
    // the runner's default: both scales, fused by the score-weighted filter
    let m = fuse(&[Scale::ONE, Scale::SEVEN_QUARTERS], false);
    assert_eq!(
        m.fused,
        vec![Scale::SEVEN_QUARTERS],
        "the samples' disparities fit scale 1.75's range"
    );
    let m2 = fuse(&[Scale::ONE, Scale::TWO], false);
    assert_eq!(m2.fused, vec![Scale::TWO]);
    let ml = fuse(&[Scale::ONE, Scale::TWO], true);
    assert_eq!(ml.fused, vec![Scale::TWO]);
    assert!(ml.disp.data != m2.disp.data, "the seeded pass did not run");
    vec![d, f, p, m.disp, m2.disp, ml.disp]
}

/// Every shipped folder's `core.onnx` is exactly what this build emits from the folder's own
/// weights and config (`cbem reemit`), so a change of the graph emission cannot land without the
/// shipped graphs being re-emitted (and parity-tested) with it.
#[test]
fn shipped_core_graphs_are_this_builds_emission() {
    for name in ["tiny", "default", "synthetic", "real"] {
        let src = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../models")
            .join(name);
        let shipped = Manifest::load(&src).unwrap();
        let tmp = tempfile::tempdir().unwrap();
        for entry in std::fs::read_dir(&src).unwrap() {
            let path = entry.unwrap().path();
            std::fs::copy(&path, tmp.path().join(path.file_name().unwrap())).unwrap();
        }
        let got = cbem_train::export::reemit_core(tmp.path()).unwrap();
        assert_eq!(
            got.core.sha256, shipped.core.sha256,
            "models/{name}/core.onnx is not this build's emission: run `cbem reemit --model models/{name}`"
        );
        let sha = |m: &Manifest| m.core_last.as_ref().map(|e| e.sha256.clone());
        assert_eq!(
            sha(&got),
            sha(&shipped),
            "models/{name}/core_last.onnx is not this build's emission: run `cbem reemit --model models/{name}`"
        );
    }
}

/// How far the runner's 3-D convolution kernel (`--conv3d cbem`) may move `models/default`'s
/// disparity from onnxruntime's Conv: both sum the same products in float32, in another order
/// (register blocks against im2col + SGEMM), and three soft-argmin stages pass the rounding on.
/// Measured on a 1024 px window: 7.7e-4 px at most, 7e-6 on average; on this sample, with the
/// hourglasses' upsampling on the runner's kernel too, 0.8e-3 to 1.2e-3 at most (as the
/// epilogue's summation order changed), 5.5e-6 on average. A
/// wrong tap, pad or weight layout moves disparities by pixels.
const KERNEL_PARITY_MAX_PX: f32 = 2e-3;
const KERNEL_PARITY_MEAN_PX: f64 = 1e-4;

#[test]
fn the_runners_conv3d_kernel_matches_onnxruntimes_conv_on_the_default_model() {
    use cbem_runner::ort::Conv3dKernel;
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = root.join("models/default");
    let lib = cbem_runner::ort::locate(None)
        .unwrap_or_else(|e| panic!("{e} (run scripts/setup-ort.sh first)"));
    let env = cbem_runner::ort::init(&lib).unwrap();
    let mut ours = Engine::load_with(&env, &dir, 2, Conv3dKernel::Cbem).unwrap();
    let mut theirs = Engine::load_with(&env, &dir, 2, Conv3dKernel::Onnxruntime).unwrap();
    // the aggregation's stride-1 3x3x3 convolutions: 1x1x1 and strided ones stay onnxruntime's
    // (22 of them in `models/default`, 15 of which absorb the LeakyRelu after them); the
    // hourglasses' upsampling ConvTranspose nodes run on the runner's kernel too
    let (nodes, fused) = ours.conv3d_nodes();
    assert!(nodes >= 20 && fused >= 10, "{nodes} nodes, {fused} fused");
    assert_eq!(theirs.conv3d_nodes(), (0, 0));
    let pairs = cbem_core::dataset::list_pairs(
        &root.join("samples/city-c"),
        cbem_core::dataset::Format::Us3d,
    )
    .unwrap();
    let s = cbem_core::dataset::load_sample(&pairs[0]).unwrap();
    let (l, r) = (&s.left, &s.right);
    let (a, sa) = ours.core(l, r, None).unwrap();
    let (b, sb) = theirs.core(l, r, None).unwrap();
    let diff = |x: &[f32], y: &[f32]| {
        let d: Vec<f32> = x.iter().zip(y).map(|(p, q)| (p - q).abs()).collect();
        let mean = d.iter().map(|&v| v as f64).sum::<f64>() / d.len() as f64;
        (d.into_iter().fold(0.0f32, f32::max), mean)
    };
    let (max, mean) = diff(&a.data, &b.data);
    let (smax, _) = diff(&sa.data, &sb.data);
    eprintln!(
        "conv3d kernel on {nodes} nodes ({fused} fused) vs onnxruntime: disparity max \
         {max:.2e}, mean {mean:.2e}; sigma max {smax:.2e}"
    );
    assert!(max <= KERNEL_PARITY_MAX_PX, "max {max}");
    assert!(mean <= KERNEL_PARITY_MEAN_PX, "mean {mean}");
    assert!(smax <= KERNEL_PARITY_MAX_PX, "sigma max {smax}");
}

/// How far bf16 operands (`--conv3d cbem-bf16`) may move `models/default`'s core disparity on
/// the bundled sample from onnxruntime's f32 Conv. Each operand keeps 8 significant bits (a
/// relative rounding of at most 2^-9), which the cost volumes' soft-argmin turns into
/// hundredths of a pixel, and into whole pixels only where two hypotheses are nearly tied:
/// measured 7.0e-3 px on average and no pixel over 1 px on this sample, 7.0e-3 and 0.023 % of
/// the pixels on the 2048 px mosaic of docs/DESIGN.md §8. The bounds are about four and ten
/// times those figures; a wrong pair
/// layout or packing moves most pixels by pixels (a swapped weight pair did in the kernel test).
const BF16_MEAN_PX: f64 = 0.03;
const BF16_OVER_1PX: f64 = 0.002;

#[test]
fn bf16_operands_stay_near_onnxruntimes_f32_on_the_default_model() {
    use cbem_runner::ort::Conv3dKernel;
    if Conv3dKernel::CbemBf16.resolve() != Conv3dKernel::CbemBf16 {
        eprintln!("no AVX-512 BF16 kernel on this CPU: nothing to check");
        return;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = root.join("models/default");
    let lib = cbem_runner::ort::locate(None)
        .unwrap_or_else(|e| panic!("{e} (run scripts/setup-ort.sh first)"));
    let env = cbem_runner::ort::init(&lib).unwrap();
    let mut ours = Engine::load_with(&env, &dir, 2, Conv3dKernel::CbemBf16).unwrap();
    let mut theirs = Engine::load_with(&env, &dir, 2, Conv3dKernel::Onnxruntime).unwrap();
    let pairs = cbem_core::dataset::list_pairs(
        &root.join("samples/city-c"),
        cbem_core::dataset::Format::Us3d,
    )
    .unwrap();
    let s = cbem_core::dataset::load_sample(&pairs[0]).unwrap();
    let (a, _) = ours.core(&s.left, &s.right, None).unwrap();
    let (b, _) = theirs.core(&s.left, &s.right, None).unwrap();
    let d: Vec<f64> = a
        .data
        .iter()
        .zip(&b.data)
        .map(|(p, q)| f64::from((p - q).abs()))
        .collect();
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    let over = d.iter().filter(|&&v| v > 1.0).count() as f64 / d.len() as f64;
    eprintln!(
        "bf16 operands vs onnxruntime f32: disparity mean {mean:.2e} px, {over:.2e} over 1 px"
    );
    assert!(
        mean > 0.0,
        "bf16 operands changed nothing: the f32 path ran"
    );
    assert!(mean <= BF16_MEAN_PX, "mean {mean}");
    assert!(over <= BF16_OVER_1PX, "over 1 px {over}");
}
