//! The simulator as a live source: scene `derive(seed, i)` for frame `i`,
//! with ground truth, at a given rate or as fast as it renders.

use super::{Pacer, Rate, Source, SourceError};
use crate::annotation::Annotation;
use crate::frame::{Frame, Intrinsics};
use crate::sim::rng::derive;
use crate::sim::{scene, SimConfig, Simulator};

pub struct SimSource {
    sim: Simulator,
    seed: u64,
    next_index: u64,
    frames: Option<u64>,
    frame_rate: f64,
    pacer: Pacer,
    clean_depth: Vec<f32>,
}

impl SimSource {
    /// Frames of `seed`; `frames: None` renders forever. `frame_rate` sets
    /// the simulated clock (timestamps) and, with `Rate::Fps`, the pace.
    pub fn new(
        config: SimConfig,
        seed: u64,
        frames: Option<u64>,
        frame_rate: f64,
        rate: Rate,
    ) -> SimSource {
        SimSource {
            sim: Simulator::new(config),
            seed,
            next_index: 0,
            frames,
            frame_rate,
            pacer: Pacer::new(rate),
            clean_depth: Vec::new(),
        }
    }

    /// Scene seed of frame `index` of recording seed `seed`.
    pub fn scene_seed(seed: u64, index: u64) -> u64 {
        derive(seed, index)
    }
}

impl Source for SimSource {
    fn describe(&self) -> String {
        format!(
            "sim:seed={}:split={}",
            self.seed,
            self.sim.config.split.name()
        )
    }

    fn intrinsics(&self) -> Intrinsics {
        self.sim.config.intrinsics
    }

    fn frame_rate(&self) -> f64 {
        self.frame_rate
    }

    fn next_frame(
        &mut self,
        frame: &mut Frame,
        annotation: &mut Annotation,
    ) -> Result<bool, SourceError> {
        if self.frames.is_some_and(|n| self.next_index >= n) {
            return Ok(false);
        }
        self.pacer.wait();
        let i = self.next_index;
        let scene = scene::layout(Self::scene_seed(self.seed, i), self.sim.config.split);
        self.sim
            .render_into(&scene, frame, annotation, &mut self.clean_depth);
        frame.sequence = i;
        frame.timestamp_us = (i as f64 * 1e6 / self.frame_rate).round() as u64;
        self.next_index += 1;
        Ok(true)
    }
}
