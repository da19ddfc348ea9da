//! `heatcorr bench train-step`: the training step and the network's share of it (the host passes that
//! `train` runs, and burn's autodiff for comparison), with the matrix product throughput of the CPU
//! backend beside faer's, so a slow step can be traced to its cause.

use clap::Args;
use heatcorr::fmnet::data::TrainingShape;
use heatcorr::fmnet::model::{FmNet, FmNetConfig};
use heatcorr::fmnet::schedule::HeatSchedule;
use heatcorr::fmnet::train::{train, TrainConfig, TrainOptions};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

#[derive(Args)]
pub struct TrainStepBench {
    /// Steps timed (after one warm-up step); the median is reported.
    #[arg(long, default_value_t = 8)]
    pub steps: usize,
    /// Vertices per shape and step.
    #[arg(long, default_value_t = 1500)]
    pub vertices: usize,
    #[arg(long, default_value_t = 7)]
    pub blocks: usize,
    #[arg(long, default_value_t = 120)]
    pub k: usize,
    /// Batch normalisation on (the shipped model's setting).
    #[arg(long)]
    pub batch_norm: bool,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// A shape with an exactly M-orthonormal random basis (uniform mass; Gram-Schmidt) and random
/// descriptors: the step's cost does not depend on the values.
fn random_shape(rng: &mut ChaCha8Rng, name: &str, n: usize, k: usize) -> TrainingShape {
    let width = heatcorr::fmnet::SHOT_DIM;
    let q = faer::Mat::from_fn(n, k, |_, _| rng.random_range(-1.0..1.0))
        .qr()
        .compute_thin_Q();
    let scale = (n as f64).sqrt();
    let phi = faer::Mat::from_fn(n, k, |i, j| q[(i, j)] * scale);
    let evals: Vec<f64> = (0..k)
        .map(|i| 4.0 * std::f64::consts::PI * i as f64)
        .collect();
    let desc: Vec<f32> = (0..n * width)
        .map(|_| rng.random_range(-0.1..0.1))
        .collect();
    TrainingShape::new(
        name,
        (phi.as_ref(), &evals),
        vec![1.0 / n as f64; n],
        (desc, width),
        k,
    )
    .expect("valid random shape")
}

/// GFLOP/s of an (m x w) (w x w) f32 product: burn's CPU backend and faer.
fn matmul_rates(m: usize, w: usize, reps: usize) -> (f64, f64) {
    use burn::tensor::{Device, Tensor, TensorData};
    let flops = 2.0 * (m * w * w) as f64;
    let dev = Device::flex();
    let a = Tensor::<2>::from_data(TensorData::new(vec![0.5f32; m * w], [m, w]), &dev);
    let b = Tensor::<2>::from_data(TensorData::new(vec![0.25f32; w * w], [w, w]), &dev);
    let mut times = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        let c = a.clone().matmul(b.clone());
        let _ = c.into_data();
        times.push(t.elapsed().as_secs_f64());
    }
    let burn_rate = flops / median(times) / 1e9;
    let fa = faer::Mat::<f32>::from_fn(m, w, |_, _| 0.5);
    let fb = faer::Mat::<f32>::from_fn(w, w, |_, _| 0.25);
    let mut times = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        let c = &fa * &fb;
        std::hint::black_box(&c);
        times.push(t.elapsed().as_secs_f64());
    }
    (burn_rate, flops / median(times) / 1e9)
}

pub fn run(args: TrainStepBench) -> Result<(), String> {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let n = args.vertices + args.vertices / 3;
    let shapes = vec![
        random_shape(&mut rng, "a", n, args.k),
        random_shape(&mut rng, "b", n, args.k),
    ];
    let model = FmNetConfig {
        blocks: args.blocks,
        batch_norm: args.batch_norm,
        ..Default::default()
    };
    let cfg = TrainConfig {
        model: model.clone(),
        k: args.k,
        iterations: args.steps + 1,
        subset_size: args.vertices,
        schedule: HeatSchedule::constant(0.01).map_err(|e| e.to_string())?,
        validation_pairs: 0,
        validate_every: 0,
        checkpoint_every: 0,
        ..Default::default()
    };
    let mut times = Vec::new();
    let mut last = Instant::now();
    train(
        &shapes,
        &[],
        &cfg,
        &TrainOptions::default(),
        |_| {
            times.push(last.elapsed().as_secs_f64());
            last = Instant::now();
        },
        &AtomicBool::new(false),
    )
    .map_err(|e| e.to_string())?;
    let step = median(times[1..].to_vec());

    // the network alone: forward of both subsets and backward of a scalar of its output
    use burn::tensor::{Device, Tensor, TensorData};
    let dev = Device::flex().autodiff();
    let net = FmNet::init(&model, &dev).map_err(|e| e.to_string())?;
    let w = model.width;
    let m = args.vertices;
    let x = Tensor::<2>::from_data(
        TensorData::new(shapes[0].desc[..m * w].to_vec(), [m, w]),
        &dev,
    );
    let y = Tensor::<2>::from_data(
        TensorData::new(shapes[1].desc[..m * w].to_vec(), [m, w]),
        &dev,
    );
    let mut net_times = Vec::new();
    for _ in 0..args.steps.max(3) {
        let t = Instant::now();
        let (fx, fy) = heatcorr::fmnet::train::siamese_features(&net, &model, x.clone(), y.clone());
        let loss = fx.square().sum() + fy.square().sum();
        let _g = loss.backward();
        net_times.push(t.elapsed().as_secs_f64());
    }
    let net_fb_burn = median(net_times);
    // the same on the host passes (what `train` runs on the CPU)
    use heatcorr::fmnet::host_net::{Batch, HostNet};
    let host = HostNet::from_net(&net, &model);
    let bx = Batch::from_rows(&shapes[0].desc[..m * w], m, w);
    let by = Batch::from_rows(&shapes[1].desc[..m * w], m, w);
    let mut host_times = Vec::new();
    for _ in 0..args.steps.max(3) {
        let t = Instant::now();
        let mut grads = host.zero_grads();
        for b in [&bx, &by] {
            let (f, tape) = host.forward_taped(b).map_err(|e| e.to_string())?;
            let g = Batch {
                v: f.v.iter().map(|v| 2.0 * v).collect(),
                ..f
            };
            host.backward(tape, &g, &mut grads)
                .map_err(|e| e.to_string())?;
        }
        std::hint::black_box(&grads);
        host_times.push(t.elapsed().as_secs_f64());
    }
    let net_fb = median(host_times);
    let (burn_gflops, faer_gflops) = matmul_rates(2 * m, w, 10);
    // two Linear per block, forward = 1 product, backward = 2 products (input and weight gradients)
    let net_gflop = 3.0 * 2.0 * args.blocks as f64 * 2.0 * (2 * m * w * w) as f64 / 1e9;
    println!(
        "{}",
        serde_json::to_string_pretty(&json!({
            "vertices_per_shape": m,
            "blocks": args.blocks,
            "k": args.k,
            "batch_norm": args.batch_norm,
            "threads": rayon::current_num_threads(),
            "step_s_median": step,
            "step_s_all": times,
            "network_forward_backward_s": net_fb,
            "network_forward_backward_s_burn": net_fb_burn,
            "network_gflop_per_step": net_gflop,
            "network_effective_gflops": net_gflop / net_fb,
            "network_effective_gflops_burn": net_gflop / net_fb_burn,
            "matmul_gflops_burn_flex": burn_gflops,
            "matmul_gflops_faer": faer_gflops,
            "matmul_shape": [2 * m, w, w],
        }))
        .unwrap()
    );
    Ok(())
}
