use std::io::Write;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, bail};
use burn::module::Module;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::Device;
use serde_json::Value;
use wmunit_model::distributed::{Collective, all_reduce_gradients, all_reduce_mean};

use crate::{RunState, Schedule, Settings, resume_files};

/// The periodic evaluation's log: one JSON record per evaluation, appended.
pub const EVAL_FILE: &str = "training_eval.jsonl";

/// One rank's share of an update.
pub struct Gradients {
    pub grads: GradientsParams,
    /// The samples `grads` is the mean over (0 where this rank had none of the batch).
    pub samples: usize,
    /// Their mean loss.
    pub loss: f64,
}

/// What a progress line reports.
pub struct Progress<'a> {
    /// Updates done.
    pub done: usize,
    /// The run's length.
    pub steps: usize,
    /// The learning rate of the next update.
    pub lr: f64,
    /// Updates per second since this process started training.
    pub rate: f64,
    /// The global batch's mean loss over the updates since the last line.
    pub loss: f64,
    /// For a task that reduces more of its logged values over the ranks.
    pub collective: &'a dyn Collective,
}

/// One periodic evaluation: the record appended to [`EVAL_FILE`] and its line for people.
pub struct Evaluation {
    pub record: Value,
    pub line: String,
}

/// What one trainer adds to the loop.
pub trait Task<M: Module> {
    /// This rank's gradient for update `step` (0-based: the updates done before it). Every rank
    /// draws the same global batch and takes its share.
    fn gradients(&mut self, model: &M, step: usize) -> anyhow::Result<Gradients>;

    /// After the optimiser's update `step`: e.g. EMA weights follow the trained ones, or a
    /// codebook restarts its dead codes. Returns the model the next step trains (parameter ids
    /// kept, so the optimiser state follows).
    fn updated(&mut self, model: M, _step: usize) -> anyhow::Result<M> {
        Ok(model)
    }

    /// The text after `step N/M` on a progress line. Called on every rank at each log step (a
    /// task may reduce more values through `progress.collective`); rank 0 prints it.
    fn progress(&mut self, progress: &Progress) -> anyhow::Result<String>;

    /// The held-out evaluation after `done` updates (rank 0), `None` where there is nothing to
    /// evaluate on. Runs before a checkpoint due at the same step, so the two agree.
    fn evaluate(&mut self, _model: &M, _done: usize) -> anyhow::Result<Option<Evaluation>> {
        Ok(None)
    }

    /// Writes the published checkpoint of `model` after `done` updates into `out` (rank 0).
    /// The loop then writes the resume files and, last, `train_state.json`.
    fn save(&mut self, model: &M, out: &Path, done: usize) -> anyhow::Result<()>;
}

/// Everything around a trainer's step.
pub struct TrainLoop<'a> {
    /// The checkpoint directory.
    pub out: &'a Path,
    pub schedule: Schedule,
    /// Stop with a checkpoint at this step, keeping the schedule; a resume goes on.
    pub stop_at: Option<usize>,
    /// Every how many updates a progress line, an evaluation and a checkpoint are due; each is
    /// also due at the last step (0: only there).
    pub log_every: usize,
    pub eval_every: usize,
    pub save_every: usize,
    /// Recorded in `train_state.json`, compared by [`RunState::resume_point`].
    pub settings: Settings,
    /// The data-parallel group ([`wmunit_model::distributed::Single`] alone).
    pub collective: &'a dyn Collective,
    /// Where gradients live (the training device without autodiff), for a rank without samples.
    pub device: &'a Device,
}

impl TrainLoop<'_> {
    /// Trains `model` from the start, or from `resumed` (what [`RunState::resume_point`]
    /// found), to the stop step and returns it.
    pub fn run<M: Module, T: Task<M>>(
        &self,
        resumed: Option<&RunState>,
        mut model: M,
        mut optim: ModuleOptimizer,
        task: &mut T,
    ) -> anyhow::Result<M> {
        let steps = self.schedule.steps;
        let end = self.stop_at.unwrap_or(steps).min(steps);
        let start = resumed.map_or(0, |r| r.step);
        if start >= end {
            bail!(
                "{} is at step {start}: --stop-at {end} leaves nothing to train",
                self.out.display()
            );
        }
        let lead = self.collective.rank() == 0;
        if lead {
            std::fs::create_dir_all(self.out)
                .with_context(|| format!("cannot create {}", self.out.display()))?;
            if let Some(planned) = resumed.and_then(|r| r.steps).filter(|&p| p != steps) {
                eprintln!(
                    "the run was planned for {planned} steps: the schedule goes on at {steps} steps"
                );
            }
        }
        let started = Instant::now();
        let (mut loss_sum, mut losses) = (0.0, 0usize);
        for step in start..end {
            let share = task.gradients(&model, step)?;
            let (grads, _) = all_reduce_gradients(
                &model,
                share.grads,
                share.samples,
                self.device,
                self.collective,
            )?;
            loss_sum += all_reduce_mean(share.loss, share.samples, self.collective)?;
            losses += 1;
            model = optim.step(self.schedule.lr(step), model, grads);
            model = task.updated(model, step)?;

            let done = step + 1;
            let due = |every: usize| done == end || (every > 0 && done.is_multiple_of(every));
            if due(self.log_every) {
                let line = task.progress(&Progress {
                    done,
                    steps,
                    lr: self.schedule.lr(done),
                    rate: (done - start) as f64 / started.elapsed().as_secs_f64(),
                    loss: loss_sum / losses as f64,
                    collective: self.collective,
                })?;
                if lead {
                    eprintln!("step {done}/{steps}  {line}");
                }
                (loss_sum, losses) = (0.0, 0);
            }
            if !lead {
                continue;
            }
            let evaluation = match due(self.eval_every) {
                true => task.evaluate(&model, done)?,
                false => None,
            };
            if let Some(e) = &evaluation {
                eprintln!("  {}", e.line);
            }
            if due(self.save_every) {
                task.save(&model, self.out, done)?;
                resume_files::save(self.out, &model, &optim)?;
                let state = RunState {
                    step: done,
                    steps: Some(steps),
                    settings: self.settings.clone(),
                };
                state.write(self.out)?;
            }
            // After a checkpoint due at the same step: a crash while saving leaves no row for
            // steps that a resume redoes.
            if let Some(e) = &evaluation {
                self.append_evaluation(&e.record)?;
            }
        }
        if lead {
            if end == steps {
                println!("trained {} to step {end}", self.out.display());
            } else {
                println!("stopped at step {end} of {steps}; --resume goes on");
            }
        }
        Ok(model)
    }

    fn append_evaluation(&self, record: &Value) -> anyhow::Result<()> {
        let path = self.out.join(EVAL_FILE);
        let mut line = serde_json::to_string(record)?;
        line.push('\n');
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .and_then(|mut f| f.write_all(line.as_bytes()))
            .with_context(|| format!("cannot append to {}", path.display()))
    }
}
