use std::path::PathBuf;

use anyhow::bail;
use fetalfarm_shared::model::ConfigOrDiverged;
use fetalfarm_shared::{
    Integrator, ParameterSet, Record, SimConfig, model, report::simulation as report,
};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Parameter file (TOML, `NAME = value`, optionally under `[parameters]`); parameters it
    /// does not name keep their reference values.
    #[arg(long, value_name = "FILE.toml")]
    params: Option<PathBuf>,
    /// Overrides one parameter, e.g. `--set R_PLAC=3.0`; may be repeated.
    #[arg(long = "set", value_name = "NAME=VALUE")]
    set: Vec<String>,
    /// Cardiac cycles to simulate (the last one is recorded).
    #[arg(long, default_value_t = model::DEFAULT_CYCLES)]
    cycles: u32,
    /// Time step, s (must divide the 0.43 s cycle unless a heart rate is given).
    #[arg(long, default_value_t = model::DEFAULT_DT)]
    dt: f64,
    /// Heart rate, bpm (default: the paper's 0.43 s cycle, 139.5 bpm). The period 60/HR is
    /// rounded to whole steps and the activation timings scale with it (docs/MODEL.md).
    #[arg(long, value_name = "BPM")]
    heart_rate: Option<f64>,
    /// Integrator.
    #[arg(long, value_enum, default_value_t = IntegratorArg::Euler)]
    integrator: IntegratorArg,
    /// Record every cycle instead of the last one.
    #[arg(long)]
    all_cycles: bool,
    /// Output directory (created if need be).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum IntegratorArg {
    Euler,
    Heun,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let mut params = match &a.params {
        Some(path) => ParameterSet::load(path)?,
        None => ParameterSet::reference(),
    };
    params.apply_overrides(&a.set)?;
    let config = SimConfig {
        cycles: a.cycles,
        dt: a.dt,
        integrator: match a.integrator {
            IntegratorArg::Euler => Integrator::Euler,
            IntegratorArg::Heun => Integrator::Heun,
        },
        record: if a.all_cycles {
            Record::AllCycles
        } else {
            Record::LastCycle
        },
        heart_rate: a.heart_rate,
    };
    let tracings = match model::simulate(&params, &config) {
        Ok(t) => t,
        Err(ConfigOrDiverged::Config(e)) => bail!("invalid settings: {e}"),
        Err(ConfigOrDiverged::Diverged(d)) => bail!(
            "{d}\nthe parameter set is too far from a physiological one for the explicit step; \
             try a smaller --dt"
        ),
    };
    let timing = config.timing()?;
    let title = format!(
        "fetalfarm forward run: {} cycles of {} s ({:.1} bpm), dt = {} s, {:?}{}",
        a.cycles,
        timing.t_c,
        timing.bpm(),
        a.dt,
        config.integrator,
        if a.params.is_some() || !a.set.is_empty() {
            ""
        } else {
            " (reference parameters)"
        }
    );
    report::write_run(&a.out, &tracings, &title).map_err(anyhow::Error::msg)?;
    let sum = report::summary(&tracings);
    let q = |n: &str| sum[n].mean;
    println!(
        "wrote {} ({} samples of 59 tracings), summary.json, tracings.svg",
        a.out.join("tracings.csv").display(),
        tracings.samples
    );
    let cvo = q("Q_LV") + q("Q_RV");
    println!(
        "mean p_AA {:.1} mmHg, p_UV {:.1} mmHg; combined ventricular output {:.0} ml/min/kg; \
         umbilical flow {:.0} ml/min/kg",
        q("p_AA"),
        q("p_UV"),
        cvo * 20.0,
        q("Q_AOM") * 20.0
    );
    Ok(())
}
