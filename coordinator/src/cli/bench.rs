use fetalfarm_shared::bench::bench;
use fetalfarm_shared::model::simd::Kernel;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Forward runs to time.
    #[arg(long, default_value_t = 1000)]
    runs: usize,
    /// Threads sharing the runs (throughput); 1 times single-threaded speed.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// SIMD kernel: avx512, avx2, sse2 or portable (default: the widest this machine has).
    #[arg(long)]
    kernel: Option<String>,
    /// Exact Jacobians to time (the median is reported).
    #[arg(long, default_value_t = 3)]
    jacobians: usize,
    /// Prints one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// `periodic` (the periodic orbit at the solver's own scheme and default tolerance) or
    /// `paper` (20 cycles of Euler from the fixed initial state).
    #[arg(long, value_enum, default_value_t = super::simulate::SolverArg::Periodic)]
    solver: super::simulate::SolverArg,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    anyhow::ensure!(a.runs > 0, "--runs must be at least 1");
    anyhow::ensure!(a.threads > 0, "--threads must be at least 1");
    let kernel = match &a.kernel {
        None => Kernel::best(),
        Some(k) => Kernel::parse(k).ok_or_else(|| {
            anyhow::anyhow!("--kernel: `{k}` is not one of avx512, avx2, sse2, portable")
        })?,
    };
    let config = a.solver.config();
    let r = bench(
        &config,
        kernel,
        a.runs,
        a.threads,
        a.runs.min(200),
        a.jacobians.max(1),
    )
    .map_err(|e| anyhow::anyhow!("--kernel: {e}"))?;
    if a.json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        println!(
            "{} forward runs ({} steps each) on {} thread{}: {:.3} s",
            r.runs,
            r.steps_per_run,
            r.threads,
            if r.threads == 1 { "" } else { "s" },
            r.seconds
        );
        println!(
            "  {:.3} ms per run, {:.0} runs/s",
            r.ms_per_run, r.runs_per_s
        );
        println!("  one run alone (latency): {:.3} ms", r.latency_ms);
        println!(
            "  solver {}: {} at dt = {} s{}",
            r.solver,
            r.integrator,
            r.dt,
            r.cycles_to_orbit
                .map_or(String::new(), |c| format!(", {c:.1} cycles to the orbit"))
        );
        println!(
            "  kernel {} ({} runs per batch); exact 72-column Jacobian of case B: {:.2} ms ({:.1} runs)",
            r.kernel, r.batch, r.jacobian_ms, r.jacobian_runs
        );
        println!(
            "  the periodic orbit's Jacobian (shooting on the last cycle): {:.2} ms ({:.1} runs)",
            r.orbit_jacobian_ms, r.orbit_jacobian_runs
        );
    }
    Ok(())
}
