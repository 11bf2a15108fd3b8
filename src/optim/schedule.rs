//! Learning-rate schedules, as pure functions of the step (so that resuming needs no state).

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// A learning-rate schedule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Schedule {
    /// The base rate throughout.
    #[default]
    Constant,
    /// The base rate times `gamma` every `step_size` epochs.
    Step {
        /// Epochs between decays.
        step_size: usize,
        /// Decay factor.
        gamma: f64,
    },
    /// One cycle per step, linear: from the base rate up to `max_lr` at `peak_fraction` of
    /// all steps, then down to `final_lr`.
    OneCycle {
        /// The peak rate.
        max_lr: f64,
        /// Where the peak sits, as a fraction of all steps.
        peak_fraction: f64,
        /// The rate at the last step.
        final_lr: f64,
    },
    /// Cosine annealing per step from the base rate to `min_lr`.
    Cosine {
        /// The final rate.
        min_lr: f64,
    },
}

impl Schedule {
    /// Checks ranges.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, reason: String| Err(Error::Config { field, reason });
        match *self {
            Schedule::Step { step_size, gamma } => {
                if step_size == 0 {
                    return bad("schedule.step_size", "must be at least 1".into());
                }
                if !(gamma > 0.0 && gamma.is_finite()) {
                    return bad(
                        "schedule.gamma",
                        format!("{gamma} must be a positive number"),
                    );
                }
            }
            Schedule::OneCycle {
                max_lr,
                peak_fraction,
                final_lr,
            } => {
                if !(max_lr > 0.0 && max_lr.is_finite()) {
                    return bad(
                        "schedule.max_lr",
                        format!("{max_lr} must be a positive number"),
                    );
                }
                if !(peak_fraction > 0.0 && peak_fraction < 1.0) {
                    return bad(
                        "schedule.peak_fraction",
                        format!("{peak_fraction} is outside (0, 1)"),
                    );
                }
                if !(final_lr > 0.0 && final_lr.is_finite()) {
                    return bad(
                        "schedule.final_lr",
                        format!("{final_lr} must be a positive number"),
                    );
                }
            }
            Schedule::Cosine { min_lr } => {
                if !(min_lr >= 0.0 && min_lr.is_finite()) {
                    return bad("schedule.min_lr", format!("{min_lr} must be >= 0"));
                }
            }
            Schedule::Constant => {}
        }
        Ok(())
    }

    /// The rate at global step `step` (0-based) of epoch `epoch`, of `total` steps in all.
    pub fn lr(&self, base: f64, step: usize, epoch: usize, total: usize) -> f64 {
        let frac = if total > 1 {
            step as f64 / (total - 1) as f64
        } else {
            0.0
        };
        match *self {
            Schedule::Constant => base,
            Schedule::Step { step_size, gamma } => base * gamma.powi((epoch / step_size) as i32),
            Schedule::OneCycle {
                max_lr,
                peak_fraction,
                final_lr,
            } => {
                if frac <= peak_fraction {
                    base + (max_lr - base) * frac / peak_fraction
                } else {
                    max_lr + (final_lr - max_lr) * (frac - peak_fraction) / (1.0 - peak_fraction)
                }
            }
            Schedule::Cosine { min_lr } => {
                min_lr + 0.5 * (base - min_lr) * (1.0 + (std::f64::consts::PI * frac).cos())
            }
        }
    }
}
