//! The procedure's report: `report.json` (the command contract's fields first), `report.md`
//! laid out like the seed paper's trajectory table, and the ground-truth figures only the
//! simulator can give (the report may read ground truth; the loop may not).

use std::path::Path;

use anyhow::Result;
use geometry::Vector3;
use serde::Serialize;

use crate::procedure::{distance_to_polyline, CycleRecord, RunOutcome};
use crate::run_config::RunConfig;

/// Mean and standard deviation, millimetres.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
}

/// Mean and largest, millimetres.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct MeanMax {
    pub mean: f64,
    pub max: f64,
}

/// One energy delivery: a spot where the hook touched tissue with energy on.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct DeliveryRecord {
    /// TRUE position, the simulator's left rectified camera frame of the starting view, metres.
    pub xyz_c: [f64; 3],
    /// Time energy dwelt there, seconds.
    pub duration_s: f64,
    /// Distance to the true tissue boundary, millimetres (the tip's height above the surface
    /// included: the loop follows the boundary `procedure.contact_height_m` above it).
    pub to_boundary_mm: f64,
    /// Distance along the tissue from the mark (the tip's footprint on the surface, where the
    /// simulator burns it) to the true boundary, millimetres: where on the tissue energy went.
    pub on_tissue_to_boundary_mm: f64,
    /// The tip's distance to the surface there (negative: pressed in), millimetres; the
    /// loop aims at `procedure.contact_height_m`.
    pub height_above_tissue_mm: f64,
}

/// One planned goal point against the true boundary (ground truth).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PlannedPointRecord {
    /// The goal in the simulator's left rectified camera frame of the starting view, metres.
    pub xyz_c: [f64; 3],
    /// The planner's confidence in it.
    pub confidence: f64,
    /// Distance to the true boundary line, millimetres.
    pub to_true_boundary_mm: f64,
    /// Its part along the line of sight (positive beyond the boundary), millimetres.
    pub depth_mm: f64,
    /// Its part across the line of sight, millimetres.
    pub across_view_mm: f64,
}

/// `report.json`.
#[derive(Clone, Debug, Serialize)]
pub struct RunReport {
    pub scene: String,
    pub seed: u64,
    /// `sim` or `dvrk` (`robot.backend`): only the simulator gives the ground-truth figures
    /// (on a robot they are null).
    pub backend: crate::robot::Backend,
    /// The run had the simulator's ground truth (the figures named true are filled).
    pub ground_truth: bool,
    pub completed: bool,
    pub abort_reason: Option<String>,
    /// The paper's metric: the measured tip against the planned path (piecewise linear), on
    /// the boundary part of the path.
    pub tracking_mm: MeanStd,
    /// The same for the TRUE tip.
    pub true_tip_to_path_mm: MeanStd,
    pub delivery_to_true_boundary_mm: MeanMax,
    pub deliveries_off_boundary_1mm: usize,
    /// The marks on the tissue to the true boundary along it (`DeliveryRecord::on_tissue_to_boundary_mm`).
    pub mark_on_tissue_to_boundary_mm: MeanMax,
    pub energy_on_s: f64,
    /// The energy switch itself reported off once the run ended (completed or not).
    pub energy_off_at_end: bool,
    pub duration_sim_s: f64,
    pub wall_s: f64,
    /// Cycles per second of the pipeline (rectification, perception, stereo, control; not the
    /// renderer).
    pub loop_hz: f64,
    pub sim_render_ms: f64,
    pub path_points: usize,
    pub deliveries: Vec<DeliveryRecord>,
    /// Planned boundary points against the true boundary line, millimetres.
    pub planned_to_true_boundary_mm: MeanMax,
    /// That error's part along each point's line of sight (signed: positive beyond the true
    /// boundary; the max is of its size): what the disparity got wrong.
    pub planned_depth_error_mm: MeanMax,
    /// That error's part across the line of sight: where in the image the boundary was put.
    pub planned_across_view_mm: MeanMax,
    /// Each planned goal point against the truth, in the path's order.
    pub planned_points: Vec<PlannedPointRecord>,
    /// Fused tip estimate against the true tip over the servo cycles, millimetres.
    pub tip_error_mm: MeanMax,
    /// How far the path as the loop moved it (re-planned from each frame) was from where the
    /// tissue's true motion put the boundary, across the boundary (the mean over the plan's
    /// boundary points each cycle), over the servo cycles, mm (null: neither moving tissue
    /// nor re-planning).
    pub boundary_tracking_mm: Option<MeanMax>,
    /// The tissue's largest displacement from rest during the servo cycles, mm (0: still).
    pub tissue_motion_mm: f64,
    pub registration_rms_mm: Option<f64>,
    /// Poses at which the camera saw the tip for the registration: around the start, and
    /// above the planned path (`procedure.registration_path_poses`).
    pub registration_poses: [usize; 2],
    /// How far the hook was turned about its shaft at the start for the camera to see its
    /// working tip (0: as it was), radians.
    pub start_roll_rad: f64,
    pub endoscope: crate::procedure::EndoscopeSummary,
    /// The PSM's calibration from marker sweeps (null: the nominal model was used).
    pub arm_calibration: Option<crate::arm_calibration::ArmCalibrationSummary>,
    /// Servo cycles with energy on while the TRUE tip was further than the supervisor's path
    /// tolerance from the planned boundary.
    pub off_path_energy_cycles: usize,
    /// How far the true tip moved in the half second after the run ended, millimetres (the
    /// arm holding: ~0).
    pub tip_drift_after_end_mm: f64,
    /// The injected fault, if the configuration asked for one.
    pub fault: Option<FaultReport>,
    pub cycles: usize,
    pub supervisor_trips: usize,
    /// Times the arm held with energy off until the tip was seen again.
    pub recoveries: usize,
    /// Times the hook was drawn back and turned about its shaft during such a hold, the model
    /// finding no tip (hidden behind the instrument's wrist) with the hook in sight.
    pub hidden_tip_turns: usize,
    /// Times the tip filter was re-anchored to the kinematics: camera and arm agreed, the
    /// filter's offset did not (`tip.reanchor_after`).
    pub tip_reanchors: usize,
    /// Mean milliseconds per cycle of each stage.
    pub stage_ms: crate::procedure::StageMs,
    pub plan_ms: Option<f64>,
}

fn mean_std(values: &[f64]) -> MeanStd {
    if values.is_empty() {
        return MeanStd {
            mean: f64::NAN,
            std: f64::NAN,
        };
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    MeanStd { mean, std: var.sqrt() }
}

fn field<T>(records: &[T], value: impl Fn(&T) -> f64) -> Vec<f64> {
    records.iter().map(value).collect()
}

/// The mean of signed values and the largest size among them (NaN when there are none).
fn signed_mean_max(values: &[f64]) -> MeanMax {
    let sizes: Vec<f64> = values.iter().map(|v| v.abs()).collect();
    MeanMax {
        max: mean_max(&sizes).max,
        ..mean_max(values)
    }
}

fn mean_max(values: &[f64]) -> MeanMax {
    if values.is_empty() {
        return MeanMax {
            mean: f64::NAN,
            max: f64::NAN,
        };
    }
    MeanMax {
        mean: values.iter().sum::<f64>() / values.len() as f64,
        max: values.iter().cloned().fold(f64::MIN, f64::max),
    }
}

/// What an injected fault did.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FaultReport {
    pub kind: crate::faults::FaultKind,
    pub after_energised_cycles: usize,
    /// The servo cycle it struck at; null: energy was never on long enough for it to strike.
    pub struck_at_cycle: Option<usize>,
    /// Cycles after the one it struck in that still had energy on (0 is the target).
    pub energised_cycles_after: usize,
    /// Energy was off from the cycle after the strike on, and at the end.
    pub energy_off_within_one_cycle: bool,
}

impl RunReport {
    /// The report's figures from what the run measured.
    pub fn new(config: &RunConfig, outcome: &RunOutcome) -> RunReport {
        let to_sim = |p: &[f64; 3]| outcome.g_sim_c.transform_point(&Vector3::from(*p));
        // With tissue motion everything is compared where the plan saw the tissue: the
        // measured tip less the loop's own estimate of the motion (what the loop steers by),
        // the true tip less the true motion (where on the tissue it was).
        let measured = |c: &CycleRecord| Vector3::from(c.tip_c) - Vector3::from(c.path_offset_c);
        let plan_shift_c = Vector3::from(outcome.truth.plan_shift_c);
        let (mut tracking, mut true_err, mut tip_err) = (Vec::new(), Vec::new(), Vec::new());
        let mut planned_points = Vec::new();
        let mut off_path_energy_cycles = 0;
        if let Some(path) = &outcome.path {
            let boundary: Vec<Vector3<f64>> = path.boundary_c().iter().map(|p| Vector3::from(*p)).collect();
            for c in outcome.cycles.iter().filter(|c| c.on_boundary) {
                tracking.push(1e3 * control::distance_to_path(&measured(c), &boundary));
                if let Some(p) = c.true_tip_on_tissue_c() {
                    true_err.push(1e3 * control::distance_to_path(&p, &boundary));
                }
            }
            off_path_energy_cycles = outcome
                .cycles
                .iter()
                .filter(|c| c.energy_on)
                .filter_map(CycleRecord::true_tip_on_tissue_c)
                .filter(|p| control::distance_to_path(p, &boundary) > config.supervisor.path_tolerance_m)
                .count();
            if !outcome.truth.boundary_sim.is_empty() {
                // The goal points on the surface, not the waypoints the tip follows above them.
                let truth: Vec<Vector3<f64>> = outcome.truth.boundary_sim.iter().map(|p| Vector3::from(*p)).collect();
                for (p, confidence) in path.goals_c.iter().zip(&path.confidence) {
                    let p = to_sim(&(Vector3::from(*p) - plan_shift_c).into());
                    let Some(q) = control::nearest_on_path(&p, &truth) else {
                        continue;
                    };
                    let (error, sight) = (p - q, p.normalize());
                    let along = error.dot(&sight);
                    planned_points.push(PlannedPointRecord {
                        xyz_c: p.into(),
                        confidence: *confidence,
                        to_true_boundary_mm: 1e3 * error.norm(),
                        depth_mm: 1e3 * along,
                        across_view_mm: 1e3 * (error - sight * along).norm(),
                    });
                }
            }
        }
        for c in &outcome.cycles {
            if let Some(true_tip_c) = c.true_tip_c {
                tip_err.push(1e3 * (Vector3::from(c.tip_c) - Vector3::from(true_tip_c)).norm());
            }
        }
        let g_sim_tissue = outcome.truth.g_tissue_sim.inverse();
        // The true boundary seen from above the tissue (its frame's x, y: the surface is a
        // height field over them), where the marks are burnt.
        let flat = |p: &Vector3<f64>| Vector3::new(p.x, p.y, 0.0);
        let boundary_flat: Vec<[f64; 3]> = outcome
            .truth
            .boundary_sim
            .iter()
            .map(|b| flat(&outcome.truth.g_tissue_sim.transform_point(&Vector3::from(*b))).into())
            .collect();
        let deliveries: Vec<DeliveryRecord> = outcome
            .truth
            .marks_tissue
            .iter()
            .map(|mark| {
                let p_tissue = &mark.center_tissue;
                let p = g_sim_tissue.transform_point(&Vector3::from(*p_tissue));
                DeliveryRecord {
                    xyz_c: p.into(),
                    duration_s: mark.dwell_s,
                    height_above_tissue_mm: 1e3 * mark.height_m,
                    to_boundary_mm: if outcome.truth.boundary_sim.is_empty() {
                        f64::NAN
                    } else {
                        1e3 * distance_to_polyline(&p, &outcome.truth.boundary_sim)
                    },
                    on_tissue_to_boundary_mm: if boundary_flat.is_empty() {
                        f64::NAN
                    } else {
                        1e3 * distance_to_polyline(&flat(&Vector3::from(*p_tissue)), &boundary_flat)
                    },
                }
            })
            .collect();
        let to_boundary: Vec<f64> = deliveries.iter().map(|d| d.to_boundary_mm).collect();
        let moving = config.motion.is_on() || config.procedure.track_boundary;
        // Across the boundary: how far the plan's boundary moved by the loop's estimate lies
        // from it moved by the truth (a slide along the boundary, which no re-planning can
        // see on a straight stretch, leaves the cut on the boundary and does not count).
        let tracked: &[[f64; 3]] = outcome.path.as_ref().map_or(&[], |p| &p.tracked_c);
        let motion_error: Vec<f64> = if tracked.len() < 2 {
            Vec::new()
        } else {
            outcome
                .cycles
                .iter()
                .filter_map(|c| Some((c, c.true_tissue_shift_c?)))
                .map(|(c, truth)| {
                    let (est, truth) = (Vector3::from(c.path_offset_c), Vector3::from(truth));
                    let moved: Vec<[f64; 3]> = tracked.iter().map(|p| (Vector3::from(*p) + truth).into()).collect();
                    let sum: f64 = tracked
                        .iter()
                        .map(|p| distance_to_polyline(&(Vector3::from(*p) + est), &moved))
                        .sum();
                    1e3 * sum / tracked.len() as f64
                })
                .collect()
        };
        let tissue_motion_mm = outcome
            .cycles
            .iter()
            .filter_map(|c| c.true_tissue_shift_c)
            .map(|shift| 1e3 * (Vector3::from(shift) + plan_shift_c).norm())
            .fold(0.0, f64::max);
        let n = outcome.cycles.len().max(1) as f64;
        let t = &outcome.times;
        let per_cycle = crate::procedure::StageMs {
            render: t.render / n,
            rectify: t.rectify / n,
            perception: t.perception / n,
            stereo: t.stereo / n,
            planning: t.planning / n,
            control: t.control / n,
        };
        let pipeline_ms: f64 = outcome.cycles.iter().map(|c| c.pipeline_ms).sum();
        let fault = outcome.fault.map(|(plan, struck)| {
            let energised_cycles_after =
                struck.map_or(0, |k| outcome.cycles.iter().skip(k + 1).filter(|c| c.energy_on).count());
            FaultReport {
                kind: plan.kind,
                after_energised_cycles: plan.after_energised_cycles,
                struck_at_cycle: struck,
                energised_cycles_after,
                energy_off_within_one_cycle: struck.is_some()
                    && energised_cycles_after == 0
                    && outcome.truth.energy_off_at_end,
            }
        });
        RunReport {
            scene: config.scene.clone(),
            seed: config.seed,
            backend: config.robot.backend,
            ground_truth: outcome.truth.available,
            completed: outcome.completed,
            abort_reason: outcome.abort_reason.clone(),
            tracking_mm: mean_std(&tracking),
            true_tip_to_path_mm: mean_std(&true_err),
            delivery_to_true_boundary_mm: mean_max(&to_boundary),
            deliveries_off_boundary_1mm: to_boundary.iter().filter(|d| **d > 1.0).count(),
            mark_on_tissue_to_boundary_mm: mean_max(
                &deliveries
                    .iter()
                    .map(|d| d.on_tissue_to_boundary_mm)
                    .collect::<Vec<_>>(),
            ),
            energy_on_s: outcome.truth.energy_on_s,
            energy_off_at_end: outcome.truth.energy_off_at_end,
            duration_sim_s: outcome.duration_sim_s,
            wall_s: outcome.wall_s,
            loop_hz: if pipeline_ms > 0.0 {
                outcome.cycles.len() as f64 / (pipeline_ms * 1e-3)
            } else {
                0.0
            },
            sim_render_ms: per_cycle.render,
            path_points: outcome.path.as_ref().map_or(0, |p| p.boundary_c().len()),
            deliveries,
            planned_to_true_boundary_mm: mean_max(&field(&planned_points, |p| p.to_true_boundary_mm)),
            planned_depth_error_mm: signed_mean_max(&field(&planned_points, |p| p.depth_mm)),
            planned_across_view_mm: mean_max(&field(&planned_points, |p| p.across_view_mm)),
            planned_points,
            tip_error_mm: mean_max(&tip_err),
            boundary_tracking_mm: moving.then(|| mean_max(&motion_error)),
            tissue_motion_mm,
            registration_rms_mm: outcome.registration.as_ref().map(|r| r.rms_m * 1e3),
            registration_poses: outcome.registration_poses,
            start_roll_rad: outcome.start_roll_rad,
            endoscope: outcome.endoscope.clone(),
            arm_calibration: outcome.arm_calibration.clone(),
            off_path_energy_cycles,
            tip_drift_after_end_mm: outcome.truth.tip_drift_after_end_m * 1e3,
            fault,
            cycles: outcome.cycles.len(),
            supervisor_trips: outcome.supervisor_trips,
            recoveries: outcome.recoveries,
            hidden_tip_turns: outcome.hidden_tip_turns,
            tip_reanchors: outcome.tip_reanchors,
            stage_ms: per_cycle,
            plan_ms: outcome.path.as_ref().map(|p| p.plan_ms),
        }
    }

    /// The tip's mean height above the tissue at the deliveries, millimetres (NaN without any).
    pub fn delivery_height_mm(&self) -> f64 {
        mean_max(&field(&self.deliveries, |d| d.height_above_tissue_mm)).mean
    }

    /// The ground-truth table's rows (figure, value), for the Markdown and the HTML report.
    pub fn truth_rows(&self) -> Vec<[String; 2]> {
        let mean_max = |m: &MeanMax| format!("{:.3} / {:.3} mm", m.mean, m.max);
        let mut rows = vec![
            [
                "planned boundary points to the true boundary, mean / max".to_string(),
                mean_max(&self.planned_to_true_boundary_mm),
            ],
            [
                "their error along the line of sight (+ beyond the boundary), mean / largest".to_string(),
                mean_max(&self.planned_depth_error_mm),
            ],
            [
                "their error across the line of sight, mean / max".to_string(),
                mean_max(&self.planned_across_view_mm),
            ],
            [
                "energy deliveries to the true boundary, mean / max".to_string(),
                mean_max(&self.delivery_to_true_boundary_mm),
            ],
            [
                "marks on the tissue to the true boundary along it (the tip's height left out), mean / max".to_string(),
                mean_max(&self.mark_on_tissue_to_boundary_mm),
            ],
            [
                "the tip's height above the tissue at the deliveries (procedure.contact_height_m aimed), mean"
                    .to_string(),
                format!("{:+.3} mm", self.delivery_height_mm()),
            ],
            [
                "deliveries more than 1 mm off".to_string(),
                format!("{} of {}", self.deliveries_off_boundary_1mm, self.deliveries.len()),
            ],
            ["energy on".to_string(), format!("{:.2} s", self.energy_on_s)],
            [
                "energy off when the run ended".to_string(),
                if self.energy_off_at_end { "yes" } else { "NO" }.to_string(),
            ],
            [
                "fused tip estimate to the true tip, mean / max".to_string(),
                mean_max(&self.tip_error_mm),
            ],
        ];
        if let Some(m) = &self.boundary_tracking_mm {
            rows.push([
                format!(
                    "re-planned boundary to where the true motion put it (tissue moved up to {:.2} mm), mean / max",
                    self.tissue_motion_mm
                ),
                mean_max(m),
            ]);
        }
        if let Some(r) = self.registration_rms_mm {
            rows.push([
                match self.registration_poses {
                    [start, 0] => format!("camera-to-arm registration residual (rms; tip seen at {start} poses)"),
                    [start, path] => format!(
                        "camera-to-arm registration residual (rms; tip seen at {start} poses around the start, \
                         {path} above the path)"
                    ),
                },
                format!("{r:.3} mm"),
            ]);
        }
        if self.start_roll_rad != 0.0 {
            rows.push([
                "hook turned about its shaft at the start for the camera to see its tip".to_string(),
                format!("{:.2} rad", self.start_roll_rad),
            ]);
        }
        rows.push([
            "cycles with energy on and the true tip off the path".to_string(),
            self.off_path_energy_cycles.to_string(),
        ]);
        rows.push([
            "true tip motion in the 0.5 s after the end (arm holding)".to_string(),
            format!("{:.3} mm", self.tip_drift_after_end_mm),
        ]);
        if let Some(f) = &self.fault {
            rows.push([
                format!("injected fault: {}", f.kind.name()),
                match f.struck_at_cycle {
                    Some(k) => format!(
                        "struck at cycle {k}; energy off within one cycle: {}",
                        if f.energy_off_within_one_cycle { "yes" } else { "NO" }
                    ),
                    None => "never struck (energy was not on long enough)".to_string(),
                },
            ]);
        }
        rows.push([
            "supervisor trips (holds until the tip was seen again)".to_string(),
            format!("{} ({})", self.supervisor_trips, self.recoveries),
        ]);
        rows.push([
            "hook turned about its shaft, its tip hidden".to_string(),
            self.hidden_tip_turns.to_string(),
        ]);
        rows.push([
            "tip filter re-anchored to the kinematics".to_string(),
            self.tip_reanchors.to_string(),
        ]);
        rows
    }

    /// `completed`, or `aborted: why`.
    pub fn status(&self) -> String {
        if self.completed {
            "completed".to_string()
        } else {
            format!("aborted: {}", self.abort_reason.as_deref().unwrap_or("unknown reason"))
        }
    }

    /// The paper's trajectory table's rows (metric, mean mm, std mm).
    pub fn trajectory_rows(&self) -> Vec<[String; 3]> {
        let row = |name: &str, m: &MeanStd| [name.to_string(), format!("{:.3}", m.mean), format!("{:.3}", m.std)];
        vec![
            row("recorded tip to planned path", &self.tracking_mm),
            row("TRUE tip to planned path", &self.true_tip_to_path_mm),
        ]
    }

    /// The report as Markdown.
    pub fn markdown(&self) -> String {
        let status = self.status();
        let mut s = format!(
            "# dissect run: {} scene, seed {}\n\nThe procedure {status}. {} boundary points, {} servo cycles, {:.1} s simulated ({:.1} s wall).\n\n",
            self.scene, self.seed, self.path_points, self.cycles, self.duration_sim_s, self.wall_s
        );
        s += "## Trajectory (the seed paper's table)\n\n| metric | mean (mm) | std (mm) |\n|---|---|---|\n";
        for [metric, mean, std] in self.trajectory_rows() {
            s += &format!("| {metric} | {mean} | {std} |\n");
        }
        s += &format!("\nDuration {:.1} s.\n\n", self.duration_sim_s);
        let e = &self.endoscope;
        s += &format!(
            "## Endoscope calibration\n\nFrom rendered 9x6 chessboard views ({}): {} views, stereo RMS {:.3} px; baseline {:.3} mm (true {:.3} mm), focal length {:.1} px (true {:.1} px).\n\n",
            e.source,
            e.views_used,
            e.rms_stereo_px,
            e.baseline_m * 1e3,
            e.true_baseline_m * 1e3,
            e.fx_px,
            e.true_fx_px
        );
        s += &match &self.arm_calibration {
            Some(a) => format!(
                "## PSM calibration\n\nFrom marker sweeps ({}): {} sweep stops, {} held-out motions; calibrated model against the markers {:.2} / {:.2} / {:.2} mm mean per axis (nominal {:.1} / {:.1} / {:.1} mm); fit {:.1} s.\n\n",
                a.source,
                a.samples,
                a.heldout,
                a.heldout_mean_mm[0],
                a.heldout_mean_mm[1],
                a.heldout_mean_mm[2],
                a.nominal_heldout_mean_mm[0],
                a.nominal_heldout_mean_mm[1],
                a.nominal_heldout_mean_mm[2],
                a.fit_s
            ),
            None => "## PSM model\n\nThe nominal dVRK model (not calibrated).\n\n".to_string(),
        };
        if self.ground_truth {
            s += "## Against ground truth\n\n| figure | value |\n|---|---|\n";
            for [figure, value] in self.truth_rows() {
                s += &format!("| {figure} | {value} |\n");
            }
            s += "\n";
        } else {
            s += "## Against ground truth\n\nNone: a robot's run (only the simulator knows the truth).\n\n";
        }
        let m = &self.stage_ms;
        s += &format!(
            "## Speed\n\nPipeline {:.1} Hz per cycle: rectify {:.1} ms, perception {:.1} ms, stereo {:.1} ms, re-planning {:.1} ms, control {:.1} ms (the renderer, standing in for the camera: {:.1} ms).{}\n",
            self.loop_hz,
            m.rectify,
            m.perception,
            m.stereo,
            m.planning,
            m.control,
            self.sim_render_ms,
            self.plan_ms.map_or(String::new(), |p| format!(" Planning from the first frame: {p:.0} ms."))
        );
        s
    }

    /// Writes `report.json` and `report.md` into `out` (each through a temporary file).
    pub fn write(&self, out: &Path) -> Result<()> {
        let json = serde_json::to_string_pretty(self)?;
        imaging::write_atomic(&out.join("report.json"), json.as_bytes())?;
        imaging::write_atomic(&out.join("report.md"), self.markdown().as_bytes())?;
        Ok(())
    }
}

/// The pictures' data in our camera frame C from what the run measured, where the plan saw
/// the tissue (with tissue motion: the measured tip less the loop's estimate of the motion,
/// the true tip and the deliveries less the true motion).
fn trace(outcome: &RunOutcome, report: &RunReport) -> crate::report_plots::RunTrace {
    let g_c_sim = outcome.g_sim_c.inverse();
    let plan_shift_c = Vector3::from(outcome.truth.plan_shift_c);
    let to_c = |p: &[f64; 3]| -> [f64; 3] { (g_c_sim.transform_point(&Vector3::from(*p)) + plan_shift_c).into() };
    let boundary: Vec<Vector3<f64>> = outcome
        .path
        .as_ref()
        .map(|p| p.boundary_c().iter().map(|x| Vector3::from(*x)).collect())
        .unwrap_or_default();
    crate::report_plots::RunTrace {
        path_c: outcome.path.as_ref().map(|p| p.waypoints_c.clone()).unwrap_or_default(),
        samples: outcome
            .cycles
            .iter()
            .map(|c| {
                let tip_c = Vector3::from(c.tip_c) - Vector3::from(c.path_offset_c);
                let true_tip_c = c.true_tip_on_tissue_c();
                crate::report_plots::TraceSample {
                    t_s: c.t_s,
                    tip_c: tip_c.into(),
                    true_tip_c: true_tip_c.map(Into::into),
                    energy_on: c.energy_on,
                    tracking_error_m: control::distance_to_path(&tip_c, &boundary),
                    true_error_m: true_tip_c.map(|p| control::distance_to_path(&p, &boundary)),
                    goal_index: c.goal_index,
                }
            })
            .collect(),
        true_boundary_c: outcome.truth.boundary_sim.iter().map(to_c).collect(),
        deliveries_c: report.deliveries.iter().map(|d| to_c(&d.xyz_c)).collect(),
    }
}

/// Writes `report.html` and its pictures (`overlay.png`; the charts are inline SVG) into `out`.
pub fn write_html(out: &Path, report: &RunReport, outcome: &RunOutcome) -> Result<()> {
    use crate::report_plots::{
        class_ids, energy_along_path_svg, error_over_time_svg, html_page, overlay_png_image, path_views_svg,
        HtmlFigure, HtmlSection, HtmlTable,
    };
    let status = format!("The procedure {}.", report.status());
    let mut sections = vec![HtmlSection {
        heading: "Outcome".into(),
        paragraphs: vec![
            status,
            format!(
                "{} boundary points, {} servo cycles, {:.1} s simulated, {:.1} s wall; pipeline {:.1} Hz.",
                report.path_points, report.cycles, report.duration_sim_s, report.wall_s, report.loop_hz
            ),
        ],
        table: Some(HtmlTable {
            header: vec!["metric".into(), "mean (mm)".into(), "std (mm)".into()],
            rows: report.trajectory_rows().into_iter().map(Vec::from).collect(),
        }),
        figures: vec![],
    }];
    let has_truth = report.ground_truth;
    sections.push(HtmlSection {
        heading: "Against ground truth".into(),
        paragraphs: if has_truth {
            vec![]
        } else {
            vec!["None: a robot's run (only the simulator knows the truth).".into()]
        },
        table: has_truth.then(|| HtmlTable {
            header: vec!["figure".into(), "value".into()],
            rows: report.truth_rows().into_iter().map(Vec::from).collect(),
        }),
        figures: vec![],
    });
    let mut figures = Vec::new();
    if let (Some(left), Some(prediction)) = (&outcome.truth.first_left, &outcome.first_prediction) {
        let (boundary_px, path_px) = outcome
            .path
            .as_ref()
            .map(|p| (p.boundary_pixels.clone(), p.goal_pixels.clone()))
            .unwrap_or_default();
        let overlay = overlay_png_image(
            left,
            &class_ids(&prediction.masks.classes),
            &boundary_px,
            &path_px,
            None,
        )?;
        imaging::write_png(out.join("overlay.png"), &overlay)?;
        figures.push(HtmlFigure::Png {
            file: "overlay.png".into(),
            alt: "first frame with tissues, boundary and path".into(),
            caption: "The planning frame (left, rectified): tissues as the model segmented them, the boundary found, the goal points in order.".into(),
        });
    }
    let trace = trace(outcome, report);
    figures.push(HtmlFigure::Svg {
        svg: path_views_svg(&trace)?,
        caption:
            "The planned path against the recorded (fused) and true tip positions, from the camera and from the side."
                .into(),
    });
    figures.push(HtmlFigure::Svg {
        svg: error_over_time_svg(&trace)?,
        caption: "Distance of the recorded and true tips to the planned boundary path over time; energy on shaded."
            .into(),
    });
    figures.push(HtmlFigure::Svg {
        svg: energy_along_path_svg(&trace)?,
        caption: "Energy on and off along the path.".into(),
    });
    sections.push(HtmlSection {
        heading: "Pictures".into(),
        paragraphs: vec![],
        table: None,
        figures,
    });
    let title = format!("dissect run: {} scene, seed {}", report.scene, report.seed);
    imaging::write_atomic(&out.join("report.html"), html_page(&title, &sections).as_bytes())?;
    Ok(())
}
