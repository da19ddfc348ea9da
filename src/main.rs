//! The `heatcorr` command line. Each subcommand is a thin shell over the library; errors end in one
//! plain line on stderr and a non-zero exit, never a backtrace.

use clap::{Parser, Subcommand};
use std::process::ExitCode;

mod cli;

/// Large blocks on transparent huge pages where the kernel offers them (`heatcorr::hugepages`).
#[global_allocator]
static ALLOC: heatcorr::hugepages::HugePageAlloc = heatcorr::hugepages::HugePageAlloc;

#[derive(Parser)]
#[command(
    name = "heatcorr",
    version,
    about = "Dense shape correspondence with FM-Net trained by heat kernels"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the HTTP service (embedded SQLite, the shipped model).
    Serve(heatcorr::service::ServeConfig),
    /// Exit 0 when the service is ready (the container's HEALTHCHECK): 2xx from /readyz at the
    /// address the server listens on (`HEATCORR_ADDR`, an unspecified host probed on loopback).
    Healthcheck {
        /// The URL to probe instead [default: http://<HEATCORR_ADDR>/readyz].
        #[arg(long, env = "HEATCORR_HEALTHCHECK_URL")]
        url: Option<String>,
    },
    /// Repair, normalise, simplify and preprocess a mesh (eigenbasis, SHOT).
    Preprocess(cli::preprocess::PreprocessArgs),
    /// Train FM-Net without ground truth (heat-kernel loss, heat-decay schedule).
    Train(cli::train::TrainArgs),
    /// The vertex map from SRC to TGT with a trained model.
    Match(cli::match_cmd::MatchArgs),
    /// Geodesic error of a model's maps on pairs with ground truth.
    Eval(cli::eval::EvalArgs),
    /// Benchmarks that print JSON.
    Bench {
        #[command(subcommand)]
        what: cli::bench::BenchCommand,
    },
}

fn main() -> ExitCode {
    std::panic::set_hook(Box::new(|info| {
        let msg = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "unknown".into());
        let at = info
            .location()
            .map(|l| format!(" at {}:{}", l.file(), l.line()))
            .unwrap_or_default();
        eprintln!("heatcorr: internal error: {msg}{at} (please report this)");
    }));
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Serve(cfg) => tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .build()
            .map_err(|e| e.to_string())
            .and_then(|rt| {
                let r = rt.block_on(heatcorr::service::run(cfg));
                // past the grace period: a computation still running on a blocking thread is not
                // waited for (its request was dropped with its connection)
                rt.shutdown_timeout(std::time::Duration::from_secs(1));
                r.map_err(|e| e.to_string())
            }),
        Command::Healthcheck { url } => {
            let addr = std::env::var("HEATCORR_ADDR").ok();
            let url = url.unwrap_or_else(|| heatcorr::service::readiness_url(addr.as_deref()));
            heatcorr::service::healthcheck(&url)
        }
        Command::Preprocess(args) => cli::preprocess::run(args),
        Command::Train(args) => cli::train::run(args),
        Command::Match(args) => cli::match_cmd::run(args),
        Command::Eval(args) => cli::eval::run(args),
        Command::Bench { what } => cli::bench::run(what),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(msg) => {
            eprintln!("heatcorr: {msg}");
            ExitCode::FAILURE
        }
    }
}
