use std::path::PathBuf;

use anyhow::bail;
use fetalfarm_shared::model::ConfigOrDiverged;
use fetalfarm_shared::{
    Integrator, ParameterSet, Periodic, Record, SimConfig, model, report::simulation as report,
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
    /// `periodic` (the periodic orbit, docs/MODEL.md "Solvers") or `paper` (the paper's
    /// scheme: `--cycles` cycles from the fixed initial state, the last recorded).
    #[arg(long, value_enum, default_value_t = SolverArg::Periodic)]
    solver: SolverArg,
    /// Periodic solver: the largest change of any state over the orbit's cycle, as a
    /// fraction of the state's range.
    #[arg(long, value_name = "FRACTION", default_value_t = model::DEFAULT_ORBIT_TOLERANCE)]
    orbit_tolerance: f64,
    /// Periodic solver: the cap on the cycles of the search.
    #[arg(long, value_name = "N", default_value_t = model::DEFAULT_ORBIT_MAX_CYCLES)]
    orbit_max_cycles: u32,
    /// Cardiac cycles to simulate (the last one is recorded; default 20); paper solver only.
    #[arg(long)]
    cycles: Option<u32>,
    /// Time step, s (must divide the 0.43 s cycle unless a heart rate is given). Default:
    /// 4e-4 for `paper`, the periodic solver's own step for `periodic`.
    #[arg(long)]
    dt: Option<f64>,
    /// Heart rate, bpm (default: the paper's 0.43 s cycle, 139.5 bpm). The period 60/HR is
    /// rounded to whole steps and the activation timings scale with it (docs/MODEL.md).
    #[arg(long, value_name = "BPM")]
    heart_rate: Option<f64>,
    /// Integrator. Default: euler for `paper`, the periodic solver's own for `periodic`.
    #[arg(long, value_enum)]
    integrator: Option<IntegratorArg>,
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
    Rk4,
}

/// `--solver`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SolverArg {
    Paper,
    Periodic,
}

impl SolverArg {
    /// The run settings of this solver at its defaults.
    pub fn config(self) -> SimConfig {
        match self {
            Self::Paper => SimConfig::default(),
            Self::Periodic => SimConfig::periodic(Periodic::default()),
        }
    }
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let mut params = match &a.params {
        Some(path) => ParameterSet::load(path)?,
        None => ParameterSet::reference(),
    };
    params.apply_overrides(&a.set)?;
    let base = match a.solver {
        SolverArg::Paper => SimConfig::default(),
        SolverArg::Periodic => SimConfig::periodic(Periodic {
            tolerance: a.orbit_tolerance,
            max_cycles: a.orbit_max_cycles,
        }),
    };
    if a.solver == SolverArg::Periodic && a.cycles.is_some() {
        bail!(
            "--cycles is the paper solver's: the periodic solver runs until the orbit is found \
             (--orbit-tolerance, --orbit-max-cycles); add --solver paper for a run of --cycles cycles"
        );
    }
    let config = SimConfig {
        cycles: a.cycles.unwrap_or(model::DEFAULT_CYCLES),
        dt: a.dt.unwrap_or(base.dt),
        integrator: match a.integrator {
            None => base.integrator,
            Some(IntegratorArg::Euler) => Integrator::Euler,
            Some(IntegratorArg::Heun) => Integrator::Heun,
            Some(IntegratorArg::Rk4) => Integrator::Rk4,
        },
        record: if a.all_cycles {
            Record::AllCycles
        } else {
            Record::LastCycle
        },
        heart_rate: a.heart_rate,
        solver: base.solver,
    };
    let tracings = match model::simulate(&params, &config) {
        Ok(t) => t,
        Err(ConfigOrDiverged::Config(e)) => bail!("invalid settings: {e}"),
        Err(ConfigOrDiverged::Diverged(d)) if d.no_orbit.is_some() => {
            bail!("{d}\ntry a larger --orbit-max-cycles or --orbit-tolerance")
        }
        Err(ConfigOrDiverged::Diverged(d)) => bail!(
            "{d}\nthe parameter set is too far from a physiological one for the explicit step; \
             try a smaller --dt"
        ),
    };
    let timing = config.timing()?;
    let reference = if a.params.is_some() || !a.set.is_empty() {
        ""
    } else {
        " (reference parameters)"
    };
    let title = match tracings.cycles_to_orbit {
        None => format!(
            "fetalfarm forward run: {} cycles of {} s ({:.1} bpm), dt = {} s, {:?}{}",
            config.cycles,
            timing.t_c,
            timing.bpm(),
            config.dt,
            config.integrator,
            reference
        ),
        Some(c) => format!(
            "fetalfarm periodic orbit ({c} cycles to it) of {} s ({:.1} bpm), dt = {} s, {:?}{}",
            timing.t_c,
            timing.bpm(),
            config.dt,
            config.integrator,
            reference
        ),
    };
    report::write_run(&a.out, &tracings, &title).map_err(anyhow::Error::msg)?;
    let sum = report::summary(&tracings);
    let q = |n: &str| sum[n].mean;
    println!(
        "wrote {} ({} samples of 59 tracings), summary.json, tracings.svg",
        a.out.join("tracings.csv").display(),
        tracings.samples
    );
    if let Some(c) = tracings.cycles_to_orbit {
        println!(
            "periodic orbit in {c} cycles (tolerance {:e} of each state's range)",
            a.orbit_tolerance
        );
    }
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
