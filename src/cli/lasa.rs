//! `impedance-lfd lasa list|show`: the LASA dataset. The motion-model subcommands
//! (train, reproduce, bench, figures) live in `motion.rs` and are flattened in here.

use clap::Subcommand;
use serde::Serialize;

use impedance_lfd_core::lasa::{self, LasaShape, ShapeSummary};

use super::motion::MotionCommand;
use super::output::{Table, print_json};

#[derive(Debug, Subcommand)]
#[expect(
    clippy::large_enum_variant,
    reason = "parsed once per run and matched once; boxing would only add indirection"
)]
pub enum LasaCommand {
    /// List the shipped shapes with their demos, samples and duration.
    List {
        /// Print JSON: {"shapes": [{"name", "demos", "samples", "duration_s"}]}.
        #[arg(long)]
        json: bool,
    },
    /// Show one shape: per demo its samples, duration, start and end.
    Show {
        /// A shape name (see `lasa list`) or a path to a LASA .mat file.
        shape: String,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    #[command(flatten)]
    Motion(MotionCommand),
}

pub fn run(command: LasaCommand) -> anyhow::Result<()> {
    let dir = impedance_lfd::lasa_dir();
    match command {
        LasaCommand::List { json } => {
            let shapes = lasa::load_all_shapes(&dir)?;
            let summaries: Vec<ShapeSummary> = shapes.iter().map(LasaShape::summary).collect();
            if json {
                #[derive(Serialize)]
                struct Listing {
                    shapes: Vec<ShapeSummary>,
                }
                print_json(&Listing { shapes: summaries })
            } else {
                let mut table = Table::new(["shape", "demos", "samples", "duration_s"]);
                for s in &summaries {
                    table.row([
                        s.name.clone(),
                        s.demos.to_string(),
                        s.samples.to_string(),
                        format!("{:.3}", s.duration_s),
                    ]);
                }
                table.print();
                Ok(())
            }
        }
        LasaCommand::Show { shape, json } => {
            let shape = lasa::load_shape(&shape, &dir)?;
            show(&shape, json)
        }
        LasaCommand::Motion(command) => super::motion::run(command),
    }
}

#[derive(Serialize)]
struct DemoInfo {
    index: usize,
    samples: usize,
    duration_s: f64,
    dt_s: f64,
    start_mm: [f64; 2],
    end_mm: [f64; 2],
}

#[derive(Serialize)]
struct ShapeInfo {
    name: String,
    path: String,
    demos: Vec<DemoInfo>,
}

fn show(shape: &LasaShape, json: bool) -> anyhow::Result<()> {
    let info = ShapeInfo {
        name: shape.name.clone(),
        path: shape.path.display().to_string(),
        demos: shape
            .demos
            .iter()
            .enumerate()
            .map(|(index, d)| {
                let first = d.pos[0];
                let last = d.pos[d.len() - 1];
                DemoInfo {
                    index,
                    samples: d.len(),
                    duration_s: d.duration_s(),
                    dt_s: d.dt,
                    start_mm: [first.x, first.y],
                    end_mm: [last.x, last.y],
                }
            })
            .collect(),
    };
    if json {
        return print_json(&info);
    }
    println!("{} ({})", info.name, info.path);
    let mut table = Table::new(["demo", "samples", "duration_s", "start_mm", "end_mm"]);
    for d in &info.demos {
        table.row([
            d.index.to_string(),
            d.samples.to_string(),
            format!("{:.3}", d.duration_s),
            format!("({:.2}, {:.2})", d.start_mm[0], d.start_mm[1]),
            format!("({:.2}, {:.2})", d.end_mm[0], d.end_mm[1]),
        ]);
    }
    table.print();
    Ok(())
}
