//! `impedance-lfd train --demos DIR --out DIR`: trains a co-manipulation skill (the 3-D
//! motion model and the encoder-decoder) on recorded demonstrations and saves it.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use impedance_lfd_core::recording::load_recordings;
use impedance_lfd_core::skill::{PlanRequest, Skill, SkillOptions, train_skill};

use super::motion::progress_bar;
use super::output::{Table, print_json};

#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// Directory of recordings (`NAME.csv` + `NAME.json`), e.g. `demos`.
    #[arg(long)]
    demos: PathBuf,
    /// Directory for the skill (`skill.json`, `stiffness.json`, `motion/`).
    #[arg(long)]
    out: PathBuf,
    /// Motion-model optimiser steps.
    #[arg(long)]
    motion_steps: Option<usize>,
    /// Encoder-decoder optimiser steps.
    #[arg(long)]
    stiffness_steps: Option<usize>,
    /// Length scale of the motion model's random features (normalised units).
    #[arg(long, allow_hyphen_values = true)]
    length_scale: Option<f64>,
    /// Seed of both trainings.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Replace the skill already in --out.
    #[arg(long)]
    force: bool,
    /// Save the skill even if its training outcome marks it as unsafe to run (a force
    /// error above 0.1 of the variance, a recording its plan misses by 3 cm): for
    /// experiments such as a few optimiser steps.
    #[arg(long)]
    allow_untrusted: bool,
    #[arg(long)]
    json: bool,
}

pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let recordings = load_recordings(&args.demos)
        .with_context(|| format!("cannot load the recordings in {}", args.demos.display()))?;
    if recordings.is_empty() {
        anyhow::bail!("{}: no recordings (*.csv) found", args.demos.display());
    }
    refuse_to_replace(&args.out, args.force)?;
    let mut options = SkillOptions::default();
    if let Some(steps) = args.motion_steps {
        anyhow::ensure!(steps > 0, "--motion-steps: must be positive");
        options.motion.steps = steps;
    }
    if let Some(steps) = args.stiffness_steps {
        anyhow::ensure!(steps > 0, "--stiffness-steps: must be positive");
        options.stiffness.steps = steps;
    }
    if let Some(l) = args.length_scale {
        anyhow::ensure!(l.is_finite() && l > 0.0, "--length-scale: must be positive");
        options.motion.flow.length_scale = l;
    }
    options.refuse_untrusted = !args.allow_untrusted;
    options.motion.seed = args.seed;
    options.motion.flow.seed = args.seed;
    options.stiffness.seed = args.seed;
    let bar = progress_bar(options.motion.steps, "motion");
    let (skill, report) = train_skill(&recordings, &options, |stage, step, loss| {
        if stage == "motion" {
            bar.set_position(step as u64 + 1);
            bar.set_message(format!("{loss:.3e}"));
        }
    })?;
    bar.finish_and_clear();
    skill
        .save(&args.out)
        .with_context(|| format!("cannot save the skill in {}", args.out.display()))?;
    let total_s = started.elapsed().as_secs_f64();
    if args.json {
        return print_json(&serde_json::json!({
            "out": args.out,
            "recordings": skill.meta.recordings,
            "report": report,
            "force_limit_n": skill.meta.force_limit_n,
            "total_seconds": total_s,
        }));
    }
    println!(
        "trained on {} recordings ({} samples) in {:.1} s; saved in {}",
        report.demos,
        report.samples,
        total_s,
        args.out.display()
    );
    let mut table = Table::new(["part", "seconds", "result"]);
    table.row(vec![
        "motion model".into(),
        format!("{:.1}", report.motion_seconds),
        format!(
            "loss {:.3e}, mean distance to the demos {:.1} mm on their path ({:.1} mm on the plan's clock)",
            report.motion_final_loss,
            report.path_mean_error_m * 1e3,
            report.motion_mean_error_m * 1e3
        ),
    ]);
    table.row(vec![
        "encoder-decoder".into(),
        format!("{:.1}", report.stiffness_seconds),
        format!(
            "force NMSE {:.4}, stiffness {:.0} N/m mean ({:.0}-{:.0}), lead {:.1} cm from {:.1} N",
            report.stiffness_nmse,
            report.stiffness_mean_n_per_m,
            report.stiffness_min_n_per_m,
            report.stiffness_max_n_per_m,
            report.lead_m * 100.0,
            report.full_push_n
        ),
    ]);
    table.print();
    println!(
        "force limit from the demonstrations: {:.1} N",
        skill.meta.force_limit_n
    );
    Ok(())
}

/// Checked before training: a non-empty `out` is replaced only with `force`, and only if
/// it holds a skill (the save refuses other directories).
fn refuse_to_replace(out: &Path, force: bool) -> anyhow::Result<()> {
    anyhow::ensure!(
        !out.exists() || out.is_dir(),
        "{}: exists and is not a directory; choose another --out",
        out.display()
    );
    let Ok(entries) = std::fs::read_dir(out) else {
        return Ok(());
    };
    let mut names: Vec<String> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    if names.is_empty() {
        return Ok(());
    }
    names.sort();
    if !out.join("skill.json").exists() {
        anyhow::bail!(
            "{}: exists and is not a skill directory (it holds {}); choose another --out",
            out.display(),
            names.join(", ")
        );
    }
    anyhow::ensure!(
        force,
        "{}: holds a skill ({}) that this would replace (pass --force to replace it)",
        out.display(),
        names.join(", ")
    );
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct PlanArgs {
    /// The skill (default: the shipped `assets/skills/transport`).
    #[arg(long, value_name = "DIR")]
    skill: Option<PathBuf>,
    /// A built-in scenario (`transport`) or a scenario JSON file, for its scene.
    #[arg(long, default_value = "transport")]
    scenario: String,
    /// Plan around the scene's obstacles (the `learned-avoid` reference).
    #[arg(long)]
    avoid: bool,
    /// Print every n-th planned point in the table.
    #[arg(long, default_value_t = 25)]
    every: usize,
    #[arg(long)]
    json: bool,
}

/// `impedance-lfd plan`: the learned reference a skill plans for a scene, from its start.
pub fn plan(args: PlanArgs) -> anyhow::Result<()> {
    let dir = args
        .skill
        .unwrap_or_else(impedance_lfd::app::skill::default_skill_dir);
    let skill = Skill::load(&dir)?;
    let scenario = super::sim::Scenario::resolve(&args.scenario)?;
    let start = nalgebra::Vector3::from(scenario.scene.start_m);
    let request = PlanRequest::from_scene(&scenario.scene, start, args.avoid);
    let plan = skill.plan(&request)?;
    let points = plan.trajectory.points();
    let tangents: Vec<&Vec<f64>> = plan.obstacles.iter().flat_map(|o| &o.wrap_points).collect();
    if args.json {
        return print_json(&serde_json::json!({
            "skill": dir,
            "dt_s": plan.trajectory.t.get(1).copied().unwrap_or(0.0),
            "lead_m": skill.meta.lead_m,
            "full_push_n": skill.meta.full_push_n,
            "points": points,
            "tangent_points": tangents,
            "min_clearance_m": plan.min_clearance,
            "final_goal_distance_m": plan.trajectory.final_distance_to(&scenario.scene.goal_m),
            "warnings": plan.warnings,
        }));
    }
    let mut table = Table::new(["t_s", "x_m", "y_m", "z_m"]);
    for (k, p) in points.iter().enumerate().step_by(args.every.max(1)) {
        table.row(vec![
            format!("{:.2}", plan.trajectory.t[k]),
            format!("{:.4}", p[0]),
            format!("{:.4}", p[1]),
            format!("{:.4}", p[2]),
        ]);
    }
    table.print();
    if let Some(c) = plan.min_clearance {
        println!("minimum clearance to the safety spheres: {c:.4} m");
    }
    for w in &plan.warnings {
        println!("warning: {w}");
    }
    Ok(())
}
