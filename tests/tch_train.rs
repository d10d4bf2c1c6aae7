//! The `tch` integration: tensor batches equal the loader's gathers, tensor hardest negatives
//! equal the CPU sampler's, the HardNet loss equals its formula, TorchScript models load with
//! clear errors, and a short HardNet training on a small real (synth + build) version lowers
//! FPR95 and survives the TorchScript round trip.
//!
//! Run with `source tools/setup-torch.sh && cargo test --features tch --test tch_train`.
#![cfg(feature = "tch")]

use std::path::Path;

use porepatch::build::subjects::read_subjects;
use porepatch::build::version::{build_version, BuildOptions};
use porepatch::describe::torchscript::TorchScriptDescriptor;
use porepatch::describe::{describe_indices, Descriptor, ModelOptions};
use porepatch::eval::{fpr_at_recall, Compat};
use porepatch::procedural::{write_procedural_version, ProceduralSpec};
use porepatch::rng::SplitMix64;
use porepatch::sample::{hardest_negatives, HardestConfig, PointBatchSampler, SamplerConfig};
use porepatch::synth::{generate_workspace, SynthOptions};
use porepatch::tensor::net::{export_torchscript, L2Net, L2NetConfig};
use porepatch::tensor::{
    batch_f32, batch_u8, from_batch, hardest_negative_loss, hardest_negatives_tensor, parse_device,
    LossConfig, PatchFormat,
};
use porepatch::{Dataset, Encoding, Error, NoProgress, Normalize, RefExpect, Store};
use tch::nn::{self, ModuleT, OptimizerConfig};
use tch::{Device, Kind, Tensor};

fn procedural(dir: &Path) -> Dataset {
    let store = Store::create(dir.join("store"), Encoding::Raw).unwrap();
    let spec = ProceduralSpec {
        subjects: 2,
        labels_per_subject: 60,
        views: 3,
        test_every: 2,
        seed: 3,
    };
    write_procedural_version(&store, &spec, "p", &NoProgress).unwrap();
    Dataset::open(&store, "p").unwrap()
}

fn u8s(t: &Tensor) -> Vec<u8> {
    Vec::<u8>::try_from(&t.flatten(0, -1)).unwrap()
}

fn f32s(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(&t.to_kind(Kind::Float).flatten(0, -1)).unwrap()
}

#[test]
fn tensor_batches_equal_the_loader_gathers() {
    let dir = tempfile::tempdir().unwrap();
    let ds = procedural(dir.path());
    let n = ds.len() as u32;
    let indices: Vec<u32> = (0..n).rev().step_by(3).chain([0, 0, n - 1]).collect();

    let t = batch_u8(&ds, &indices, Device::Cpu).unwrap();
    assert_eq!(t.size(), [indices.len() as i64, 1, 64, 64]);
    assert_eq!(t.kind(), Kind::Uint8);
    let mut want = vec![0u8; indices.len() * 4096];
    ds.gather(&indices, &mut want).unwrap();
    assert!(u8s(&t) == want, "u8 batch differs from Dataset::gather");

    for (size, normalize) in [
        (32, Normalize::PerPatch),
        (64, Normalize::PerPatch),
        (32, Normalize::Unit),
        (64, Normalize::None),
    ] {
        let t = batch_f32(&ds, &indices, size, normalize, Device::Cpu).unwrap();
        assert_eq!(
            t.size(),
            [indices.len() as i64, 1, size as i64, size as i64]
        );
        assert_eq!(t.kind(), Kind::Float);
        let mut want = vec![0f32; indices.len() * size * size];
        ds.gather_f32(&indices, size, normalize, &mut want).unwrap();
        let got = f32s(&t);
        assert!(
            got.iter()
                .zip(&want)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "f32 batch {size} {normalize:?} differs from Dataset::gather_f32"
        );
    }

    // Sampler batches: anchors = indices[..B], positives = indices[B..], same label per row.
    let config = SamplerConfig {
        labels_per_batch: 16,
        seed: 9,
        ..Default::default()
    };
    let sampler = PointBatchSampler::new(&ds.train(), config).unwrap();
    let batch = sampler.batch(0, 1).unwrap();
    let (a, p) = from_batch(&ds, &batch, PatchFormat::U8, Device::Cpu).unwrap();
    assert_eq!(a.size(), [16, 1, 64, 64]);
    assert_eq!(p.size(), [16, 1, 64, 64]);
    let mut want = vec![0u8; 32 * 4096];
    ds.gather(&batch.indices, &mut want).unwrap();
    assert!(u8s(&a) == want[..16 * 4096] && u8s(&p) == want[16 * 4096..]);
    for i in 0..16 {
        assert_eq!(
            ds.label_of(batch.indices[i] as usize).unwrap(),
            batch.labels[i]
        );
        assert_eq!(
            ds.label_of(batch.indices[16 + i] as usize).unwrap(),
            batch.labels[i]
        );
    }
    let format = PatchFormat::F32 {
        size: 32,
        normalize: Normalize::PerPatch,
    };
    let (a32, _) = from_batch(&ds, &batch, format, Device::Cpu).unwrap();
    assert_eq!(a32.size(), [16, 1, 32, 32]);

    // Empty, out of range, bad size, malformed batch, unavailable device.
    assert_eq!(
        batch_u8(&ds, &[], Device::Cpu).unwrap().size(),
        [0, 1, 64, 64]
    );
    assert!(matches!(
        batch_u8(&ds, &[n], Device::Cpu),
        Err(Error::IndexOutOfRange { .. })
    ));
    assert!(matches!(
        batch_f32(&ds, &[0], 48, Normalize::None, Device::Cpu),
        Err(Error::InvalidInput { .. })
    ));
    let mut bad = batch.clone();
    bad.indices.pop();
    assert!(from_batch(&ds, &bad, PatchFormat::U8, Device::Cpu).is_err());
    assert_eq!(parse_device(Some("cpu")).unwrap(), Device::Cpu);
    assert!(parse_device(Some("gpu")).is_err());
    assert!(parse_device(Some("cuda:99")).is_err());
    if !tch::Cuda::is_available() {
        let e = parse_device(Some("cuda")).unwrap_err().to_string();
        assert!(e.contains("not available"), "{e}");
        assert_eq!(parse_device(None).unwrap(), Device::Cpu);
    }
}

fn random(rng: &mut SplitMix64, n: usize) -> Vec<f32> {
    (0..n)
        .map(|_| (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32 - 0.5)
        .collect()
}

#[test]
fn tensor_hardest_negatives_equal_the_cpu_sampler() {
    let mut rng = SplitMix64::new(17);
    let configs = [
        HardestConfig::default(),
        HardestConfig {
            eps: 0.008,
            anchor_anchor: true,
            positive_positive: true,
        },
        HardestConfig {
            eps: 0.9,
            anchor_anchor: true,
            positive_positive: false,
        },
    ];
    for (b, d) in [(2, 1), (7, 3), (64, 16), (300, 128)] {
        let mut a = random(&mut rng, b * d);
        let mut p = random(&mut rng, b * d);
        // Near-duplicates that eps must exclude, and exact duplicate rows.
        if b > 4 {
            a[d..2 * d].copy_from_slice(&p[2 * d..3 * d]);
            let row: Vec<f32> = p[3 * d..4 * d].iter().map(|v| v + 1e-4).collect();
            p[4 * d..5 * d].copy_from_slice(&row);
        }
        let ta = Tensor::from_slice(&a).reshape([b as i64, d as i64]);
        let tp = Tensor::from_slice(&p).reshape([b as i64, d as i64]);
        for config in &configs {
            let want = hardest_negatives(&a, &p, d, config).unwrap();
            let got = hardest_negatives_tensor(&ta, &tp, config)
                .unwrap()
                .to_negatives()
                .unwrap();
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                assert_eq!(
                    (g.index, g.side),
                    (w.index, w.side),
                    "b {b} d {d} {config:?} i {i}"
                );
                let tol = 1e-6 * w.distance.abs();
                assert!(
                    (g.distance - w.distance).abs() <= tol || g.distance == w.distance,
                    "b {b} d {d} i {i}: {} vs {}",
                    g.distance,
                    w.distance
                );
            }
        }
    }
    // Exact ties everywhere (small integer vectors), also between sides at different j: the
    // smallest j wins, then the side order.
    let ints = |rng: &mut SplitMix64| -> Vec<f32> {
        (0..40 * 3).map(|_| (rng.next_u64() % 3) as f32).collect()
    };
    let (ia, ip) = (ints(&mut rng), ints(&mut rng));
    let ta = Tensor::from_slice(&ia).reshape([40, 3]);
    let tp = Tensor::from_slice(&ip).reshape([40, 3]);
    for config in &configs {
        let want = hardest_negatives(&ia, &ip, 3, config).unwrap();
        let got = hardest_negatives_tensor(&ta, &tp, config)
            .unwrap()
            .to_negatives()
            .unwrap();
        assert_eq!(got, want, "ties, {config:?}");
    }
    // No admissible candidate: every distance is 0 < eps.
    let z = Tensor::zeros([2, 4], (Kind::Float, Device::Cpu));
    let none = hardest_negatives_tensor(&z, &z, &HardestConfig::default())
        .unwrap()
        .to_negatives()
        .unwrap();
    let cpu = hardest_negatives(&[0.0; 8], &[0.0; 8], 4, &HardestConfig::default()).unwrap();
    assert_eq!(none, cpu);
    assert!(none
        .iter()
        .all(|n| n.index == u32::MAX && n.distance.is_infinite()));
    // Shape errors.
    let one = Tensor::zeros([1, 4], (Kind::Float, Device::Cpu));
    assert!(hardest_negatives_tensor(&one, &one, &HardestConfig::default()).is_err());
    let other = Tensor::zeros([2, 5], (Kind::Float, Device::Cpu));
    assert!(hardest_negatives_tensor(&z, &other, &HardestConfig::default()).is_err());
}

/// HardNet's loss written out element by element (f64).
fn naive_loss(a: &[f32], p: &[f32], b: usize, d: usize, config: &LossConfig) -> f64 {
    let dist = |x: &[f32], y: &[f32], i: usize, j: usize| {
        let (mut xx, mut yy, mut xy) = (0f64, 0f64, 0f64);
        for k in 0..d {
            let (u, v) = (f64::from(x[i * d + k]), f64::from(y[j * d + k]));
            xx += u * u;
            yy += v * v;
            xy += u * v;
        }
        (xx + yy - 2.0 * xy + 1e-6).max(0.0).sqrt()
    };
    let masked = |v: f64, i: usize, j: usize| {
        let v = if i == j { v + 10.0 } else { v };
        if v < config.eps {
            v + 10.0
        } else {
            v
        }
    };
    let mut total = 0.0;
    for i in 0..b {
        let mut neg = f64::INFINITY;
        for j in 0..b {
            neg = neg.min(masked(dist(a, p, i, j), i, j));
            if config.anchor_swap {
                neg = neg.min(masked(dist(a, p, j, i), j, i));
            }
            if config.anchor_anchor {
                neg = neg.min(masked(dist(a, a, i, j), i, j));
            }
            if config.positive_positive {
                neg = neg.min(masked(dist(p, p, i, j), i, j));
            }
        }
        total += (config.margin + dist(a, p, i, i) - neg).max(0.0);
    }
    total / b as f64
}

#[test]
fn hardnet_loss_equals_its_formula_and_has_gradients() {
    let mut rng = SplitMix64::new(5);
    let (b, d) = (33, 12);
    let mut a = random(&mut rng, b * d);
    let p = random(&mut rng, b * d);
    a[..d].copy_from_slice(&p[5 * d..6 * d]); // a distance below eps
    for config in [
        LossConfig::default(),
        LossConfig {
            anchor_swap: false,
            ..Default::default()
        },
        LossConfig {
            margin: 1.2,
            anchor_anchor: true,
            positive_positive: true,
            ..Default::default()
        },
    ] {
        let ta = Tensor::from_slice(&a)
            .reshape([b as i64, d as i64])
            .set_requires_grad(true);
        let tp = Tensor::from_slice(&p).reshape([b as i64, d as i64]);
        let loss = hardest_negative_loss(&ta, &tp, &config).unwrap();
        assert_eq!(loss.size(), Vec::<i64>::new());
        let want = naive_loss(&a, &p, b, d, &config);
        let got = loss.double_value(&[]);
        assert!((got - want).abs() < 1e-5, "{config:?}: {got} vs {want}");
        loss.backward();
        let g = ta.grad();
        assert!(g.abs().sum(Kind::Double).double_value(&[]) > 0.0);
        assert!(!bool::try_from(g.isnan().any()).unwrap());
    }
    let one = Tensor::zeros([1, 4], (Kind::Float, Device::Cpu));
    assert!(hardest_negative_loss(&one, &one, &LossConfig::default()).is_err());
}

#[test]
fn torchscript_load_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let opts = ModelOptions {
        device: Some("cpu".into()),
        ..Default::default()
    };
    let garbage = dir.path().join("garbage.pt");
    std::fs::write(&garbage, b"not a zip archive").unwrap();
    let e = TorchScriptDescriptor::load(&garbage, &opts).unwrap_err();
    assert!(matches!(e, Error::Parse { .. }), "{e}");
    assert!(e.to_string().contains("garbage.pt"), "{e}");
    let missing = dir.path().join("missing.pt");
    let e = TorchScriptDescriptor::load(&missing, &opts).unwrap_err();
    assert!(
        matches!(e, Error::Io { .. }) && e.to_string().contains("missing.pt"),
        "{e}"
    );

    // A module whose output is not [B, D]: the identity on [B,1,32,32].
    let identity = dir.path().join("identity.pt");
    let mut closure = |x: &[Tensor]| vec![x[0].shallow_clone() * 1.0];
    let example = [Tensor::zeros([2, 1, 32, 32], (Kind::Float, Device::Cpu))];
    let m = tch::CModule::create_by_tracing("Id", "forward", &example, &mut closure).unwrap();
    m.save(&identity).unwrap();
    let e = TorchScriptDescriptor::load(&identity, &opts).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("identity.pt") && msg.contains("[2, 1, 32, 32]"),
        "{msg}"
    );

    let bad_size = ModelOptions {
        input_size: 48,
        ..opts.clone()
    };
    assert!(TorchScriptDescriptor::load(&identity, &bad_size).is_err());
    if !tch::Cuda::is_available() {
        let cuda = ModelOptions {
            device: Some("cuda".into()),
            ..opts
        };
        let e = TorchScriptDescriptor::load(&identity, &cuda).unwrap_err();
        assert!(e.to_string().contains("not available"), "{e}");
    }
}

/// A small real version: 3 synthetic subjects (one in the test split) through the builder.
fn real_version(dir: &Path) -> Dataset {
    let ws = dir.join("ws");
    let synth = SynthOptions {
        subjects: 2,
        seed: 21,
        width: 320,
        height: 400,
        dense_points: 1500,
        test_every: 2,
        fail_every: 0,
        ..Default::default()
    };
    generate_workspace(&ws, &synth, &NoProgress).unwrap();
    let specs = read_subjects(&ws.join("subjects.toml")).unwrap();
    let store = Store::create(dir.join("store"), Encoding::Raw).unwrap();
    let options = BuildOptions {
        pairs: 3000,
        pair_seed: 2,
        created: Some("2026-01-02T03:04:05Z".into()),
        ..Default::default()
    };
    build_version(
        &store,
        &specs,
        &options,
        "demo",
        RefExpect::Any,
        &NoProgress,
    )
    .unwrap();
    Dataset::open(&store, "demo").unwrap()
}

fn fpr95(ds: &Dataset, model: &dyn Descriptor) -> f64 {
    let pairs = ds.pairs().unwrap();
    let mut indices: Vec<u32> = pairs.iter().flat_map(|p| [p.patch_a, p.patch_b]).collect();
    indices.sort_unstable();
    indices.dedup();
    let desc = describe_indices(ds, model, &indices, &NoProgress).unwrap();
    let dim = model.dim();
    let row = |i: u32| {
        let k = indices.binary_search(&i).unwrap();
        &desc[k * dim..(k + 1) * dim]
    };
    let distances: Vec<f32> = pairs
        .iter()
        .map(|p| {
            let (x, y) = (row(p.patch_a), row(p.patch_b));
            x.iter()
                .zip(y)
                .map(|(u, v)| (u - v) * (u - v))
                .sum::<f32>()
                .sqrt()
        })
        .collect();
    let is_match: Vec<bool> = pairs.iter().map(|p| p.is_match).collect();
    fpr_at_recall(&distances, &is_match, 0.95, Compat::Exact).unwrap()
}

/// A small L2Net trained for `steps` steps on the batches `next(step)` gives: FPR95 before and
/// after, the network (with its variables) and the trained TorchScript export.
struct Trained {
    before: f64,
    after: f64,
    net: L2Net,
    _vs: nn::VarStore,
    model: TorchScriptDescriptor,
}

fn train(
    dir: &Path,
    ds: &Dataset,
    steps: usize,
    mut next: impl FnMut(usize) -> (Tensor, Tensor),
) -> Trained {
    // One intra-op thread: deterministic, and far faster than libtorch's default pool on a
    // loaded 2-core CI machine (OpenMP spinning against rayon and other test binaries).
    tch::set_num_threads(1);
    tch::manual_seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let config = L2NetConfig {
        width: 4,
        dim: 32,
        ..Default::default()
    };
    let net = L2Net::new(&vs.root(), config).unwrap();
    let opts = ModelOptions {
        input_size: 32,
        device: Some("cpu".into()),
    };
    let untrained_path = dir.join("untrained.pt");
    export_torchscript(&net, Device::Cpu, &untrained_path).unwrap();
    let untrained = TorchScriptDescriptor::load(&untrained_path, &opts).unwrap();
    assert_eq!(untrained.dim(), 32);
    let before = fpr95(ds, &untrained);
    let mut opt = nn::Adam::default().build(&vs, 0.01).unwrap();
    for step in 0..steps {
        let (a, p) = next(step);
        let loss = hardest_negative_loss(
            &net.forward_t(&a, true),
            &net.forward_t(&p, true),
            &LossConfig::default(),
        )
        .unwrap();
        opt.backward_step(&loss);
    }
    let trained_path = dir.join("trained.pt");
    export_torchscript(&net, Device::Cpu, &trained_path).unwrap();
    let model = TorchScriptDescriptor::load(&trained_path, &opts).unwrap();
    let after = fpr95(ds, &model);
    eprintln!("FPR95 untrained {before:.4}, trained {after:.4} ({steps} steps)");
    assert!(after < before, "training did not help: {before} → {after}");
    assert!(
        after < 0.5 * before,
        "training helped too little: {before} → {after}"
    );
    Trained {
        before,
        after,
        net,
        _vs: vs,
        model,
    }
}

/// [`train`] for 100 steps on point batches of 64 labels from the version's train split.
fn train_on_batches(dir: &Path, ds: &Dataset) -> Trained {
    let sampler_config = SamplerConfig {
        labels_per_batch: 64,
        seed: 1,
        ..Default::default()
    };
    let sampler = PointBatchSampler::new(&ds.train(), sampler_config).unwrap();
    let per_epoch = sampler.batches_per_epoch();
    assert!(per_epoch >= 2, "{per_epoch} batches per epoch");
    let format = PatchFormat::F32 {
        size: 32,
        normalize: Normalize::PerPatch,
    };
    train(dir, ds, 100, |step| {
        let batch = sampler
            .batch((step / per_epoch) as u64, step % per_epoch)
            .unwrap();
        from_batch(ds, &batch, format, Device::Cpu).unwrap()
    })
}

#[test]
fn hardnet_training_lowers_fpr95_and_round_trips_through_torchscript() {
    let dir = tempfile::tempdir().unwrap();
    let ds = real_version(dir.path());
    let t = train_on_batches(dir.path(), &ds);
    let (net, trained) = (&t.net, &t.model);
    assert!(t.after < t.before);

    // Round trip: the loaded module gives the in-memory network's outputs (eval mode).
    let test: Vec<u32> = ds.test().indices().step_by(7).take(300).collect();
    let input = batch_f32(&ds, &test, 32, Normalize::PerPatch, Device::Cpu).unwrap();
    let want = f32s(&tch::no_grad(|| net.forward_t(&input, false)));
    let mut pixels = vec![0u8; test.len() * 4096];
    ds.gather(&test, &mut pixels).unwrap();
    let mut got = vec![0f32; test.len() * 32];
    trained.describe(&pixels, &mut got).unwrap();
    let worst = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(worst < 1e-5, "TorchScript output differs by {worst}");
}

#[test]
fn streamed_hardnet_training_lowers_fpr95() {
    use porepatch::stream::{LoaderOptions, StreamLoader, StreamOptions, Topology};
    use porepatch::tensor::from_stream_batch;
    let dir = tempfile::tempdir().unwrap();
    let ds = real_version(dir.path());
    let shared = std::sync::Arc::new(Dataset::open(ds.store(), "demo").unwrap());
    let mut options = StreamOptions::seeded(1);
    options.views = 2;
    options.split = Some(porepatch::format::Split::Train);
    let mut loader = StreamLoader::new(
        shared,
        options,
        Topology::single(64),
        0,
        LoaderOptions::default(),
    )
    .unwrap();
    assert!(
        loader.plan().steps() >= 2,
        "{} steps per epoch",
        loader.plan().steps()
    );
    let t = train(dir.path(), &ds, 100, |_| loop {
        match loader.next() {
            Some(batch) => {
                let batch = batch.unwrap();
                let views = from_stream_batch(&batch, Device::Cpu).unwrap().chunk(2, 0);
                loader.recycle(batch);
                return (views[0].shallow_clone(), views[1].shallow_clone());
            }
            None => {
                let next = loader.epoch() + 1;
                loader.set_epoch(next).unwrap();
            }
        }
    });
    assert!(t.after < t.before);
}

/// One DMCE round (features → pycolmap mapping via `tools/dmce_map.py` → metrics → selection
/// → build) over the two synthetic subjects the models were trained on, with the untrained and
/// the briefly trained TorchScript export as candidates: the trained one must win, and the next
/// version must record it. Needs `python3` with pycolmap on PATH (`.ci/run` puts the venv first).
#[test]
fn dmce_round_selects_the_trained_model_and_records_it() {
    use porepatch::dmce::{
        evaluate_candidates, prepare_next_build, FeatureOptions, RoundCandidate, RoundOptions,
    };
    use porepatch::format::manifest::Generator;

    let dir = tempfile::tempdir().unwrap();
    let ds = real_version(dir.path());
    let t = train_on_batches(dir.path(), &ds);
    let opts = ModelOptions {
        input_size: 32,
        device: Some("cpu".into()),
    };
    let untrained = TorchScriptDescriptor::load(&dir.path().join("untrained.pt"), &opts).unwrap();
    let candidates = [
        RoundCandidate {
            name: "untrained".into(),
            descriptor: &untrained,
        },
        RoundCandidate {
            name: "trained".into(),
            descriptor: &t.model,
        },
    ];
    let subjects = read_subjects(&dir.path().join("ws").join("subjects.toml")).unwrap();
    let mapper = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tools")
        .join("dmce_map.py");
    let options = RoundOptions {
        work: dir.path().join("dmce"),
        mapper: vec!["python3".into(), mapper.display().to_string()],
        features: FeatureOptions {
            detector: porepatch::build::psift::KeypointDetector::Psift(
                porepatch::build::psift::PsiftOptions {
                    target: 1000,
                    upsample: true,
                },
            ),
            ..Default::default()
        },
        tolerance: 0.05,
    };
    let round = evaluate_candidates(&subjects, &candidates, &options, &NoProgress).unwrap();
    for c in &round.candidates {
        let a = &c.table.all;
        eprintln!(
            "{}: {:.1} registered, {:.1} sparse points, reprojection {:.3} px ({:?})",
            c.name, a.registered_images, a.sparse_points, a.mean_reprojection_error, c.seconds
        );
    }
    assert_eq!(round.selection.winner, "trained", "{:?}", round.selection);
    assert_eq!(round.winner, 1);

    let (specs, cloud) = prepare_next_build(&subjects, &options.work, round.winner, 2).unwrap();
    assert!(cloud.points > 100, "{cloud:?}");
    let store = Store::open(dir.path().join("store")).unwrap();
    let from = store.resolve("demo").unwrap();
    let weights = porepatch::ObjectId::of(&std::fs::read(dir.path().join("trained.pt")).unwrap());
    let build = BuildOptions {
        label: "v2".into(),
        generator: Generator {
            name: "trained".into(),
            architecture: "L2Net".into(),
            weights_blake3: Some(weights),
            trained_on: Some(from),
        },
        parents: vec![from],
        pairs: 500,
        ..Default::default()
    };
    let report = build_version(&store, &specs, &build, "v2", RefExpect::Any, &NoProgress).unwrap();
    assert!(report.failed.is_empty(), "{:?}", report.failed);
    let next = Dataset::open(&store, "v2").unwrap();
    let g = &next.manifest().provenance.generator;
    assert_eq!((g.name.as_str(), g.trained_on), ("trained", Some(from)));
    assert_eq!(g.weights_blake3, Some(weights));
    assert_eq!(next.manifest().parents, vec![from]);
    assert!(!next.is_empty());
}
