//! Object ids that stay with an object across frames.
//!
//! Each frame's poses are matched to the live tracks: same category,
//! centres within [`TrackerConfig::max_distance_m`], closest pairs first
//! (greedy). A matched pose takes its track's id and the protocol's
//! TRACKED flag; an unmatched one starts a track with a new id (TRACKED
//! clear on its first frame). A track that finds no pose survives
//! [`TrackerConfig::max_missed`] frames, so an id outlives a missed
//! detection or two.
//!
//! Smoothing ([`TrackerConfig::smoothing`] = α in (0, 1]) blends a matched
//! pose with its track's last one: translation and size by
//! `α · new + (1 − α) · old`, rotation by quaternion slerp with weight α.
//! At a constant speed the smoothed pose lags by `(1 − α) / α` frames;
//! α = 1 (the default) is no smoothing and no lag.

use crate::pose::Pose;
use crate::post::ObjectPose;

/// How poses are associated and smoothed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackerConfig {
    /// Largest centre distance between a track and a pose it takes, metres.
    pub max_distance_m: f64,
    /// Frames a track lives without a pose.
    pub max_missed: u32,
    /// α: weight of the new pose; 1 = no smoothing.
    pub smoothing: f64,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        TrackerConfig {
            max_distance_m: 0.10,
            max_missed: 2,
            smoothing: 1.0,
        }
    }
}

/// A pose with its track.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackedPose {
    pub object: ObjectPose,
    /// The track's id: the protocol's `object_id`.
    pub object_id: u16,
    /// The track existed before this frame (the protocol's TRACKED flag).
    pub tracked: bool,
}

#[derive(Clone, Copy, Debug)]
struct Track {
    id: u16,
    pose: Pose,
    missed: u32,
    matched: bool,
}

/// Tracks across frames; buffers reused.
#[derive(Debug)]
pub struct Tracker {
    config: TrackerConfig,
    tracks: Vec<Track>,
    pairs: Vec<(f64, usize, usize)>,
    taken: Vec<Option<usize>>,
    next_id: u16,
}

impl Tracker {
    pub fn new(config: TrackerConfig) -> Tracker {
        Tracker {
            config: TrackerConfig {
                smoothing: config.smoothing.clamp(f64::MIN_POSITIVE, 1.0),
                ..config
            },
            tracks: Vec::with_capacity(32),
            pairs: Vec::with_capacity(256),
            taken: Vec::with_capacity(32),
            next_id: 1,
        }
    }

    /// Live tracks (seen within the last `max_missed` frames).
    pub fn tracks(&self) -> usize {
        self.tracks.len()
    }

    /// One frame: `poses` in, each with its id into `out` (cleared first),
    /// in the same order.
    pub fn update(&mut self, poses: &[ObjectPose], out: &mut Vec<TrackedPose>) {
        out.clear();
        self.pairs.clear();
        for (t, track) in self.tracks.iter().enumerate() {
            for (p, pose) in poses.iter().enumerate() {
                if pose.pose.category != track.pose.category {
                    continue;
                }
                let d = (pose.pose.translation - track.pose.translation).norm();
                if d <= self.config.max_distance_m {
                    self.pairs.push((d, t, p));
                }
            }
        }
        self.pairs
            .sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
        self.taken.clear();
        self.taken.resize(poses.len(), None);
        for track in &mut self.tracks {
            track.matched = false;
        }
        for &(_, t, p) in &self.pairs {
            if self.tracks[t].matched || self.taken[p].is_some() {
                continue;
            }
            self.tracks[t].matched = true;
            self.taken[p] = Some(t);
        }
        for (p, object) in poses.iter().enumerate() {
            let mut object = *object;
            let (object_id, tracked) = match self.taken[p] {
                Some(t) => {
                    let track = &mut self.tracks[t];
                    object.pose = blend(&track.pose, &object.pose, self.config.smoothing);
                    track.pose = object.pose;
                    track.missed = 0;
                    (track.id, true)
                }
                None => {
                    let id = self.next_id;
                    self.next_id = self.next_id.checked_add(1).unwrap_or(1);
                    self.tracks.push(Track {
                        id,
                        pose: object.pose,
                        missed: 0,
                        matched: true,
                    });
                    (id, false)
                }
            };
            out.push(TrackedPose {
                object,
                object_id,
                tracked,
            });
        }
        let max_missed = self.config.max_missed;
        for track in &mut self.tracks {
            if !track.matched {
                track.missed += 1;
            }
        }
        self.tracks.retain(|t| t.missed <= max_missed);
    }
}

/// `α · new + (1 − α) · old`; rotations by slerp.
fn blend(old: &Pose, new: &Pose, alpha: f64) -> Pose {
    if alpha >= 1.0 {
        return *new;
    }
    let (a, b) = (old.isometry(), new.isometry());
    let rotation = a.rotation.slerp(&b.rotation, alpha);
    let mix = |x: crate::math::Vec3, y: crate::math::Vec3| x * (1.0 - alpha) + y * alpha;
    Pose {
        category: new.category,
        rotation: rotation.to_rotation_matrix().into_inner().into(),
        translation: mix(old.translation, new.translation),
        size: mix(old.size, new.size),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::{Mat3, Vec3};
    use crate::pose::Category;

    fn object(category: Category, x: f64) -> ObjectPose {
        ObjectPose {
            pose: Pose {
                category,
                rotation: Mat3::rot_y(0.2),
                translation: Vec3::new(x, 0.0, 0.8),
                size: Vec3::new(0.1, 0.1, 0.1),
            },
            score: 1.0,
            symmetric: false,
            instance: 1,
            frame_sequence: 0,
            timestamp_us: 0,
        }
    }

    #[test]
    fn ids_follow_objects_by_category_and_distance_and_survive_two_misses() {
        let mut tracker = Tracker::new(TrackerConfig::default());
        let mut out = Vec::new();
        tracker.update(
            &[object(Category::Mug, 0.0), object(Category::Can, 0.3)],
            &mut out,
        );
        let first: Vec<(u16, bool)> = out.iter().map(|t| (t.object_id, t.tracked)).collect();
        assert_eq!(first, [(1, false), (2, false)]);
        // Moved 3 cm, listed in the other order: same ids, tracked.
        tracker.update(
            &[object(Category::Can, 0.33), object(Category::Mug, 0.03)],
            &mut out,
        );
        let ids: Vec<(u16, bool)> = out.iter().map(|t| (t.object_id, t.tracked)).collect();
        assert_eq!(ids, [(2, true), (1, true)]);
        // A can where the mug was, 30 cm from the can: another object.
        tracker.update(&[object(Category::Can, 0.03)], &mut out);
        assert_eq!((out[0].object_id, out[0].tracked), (3, false));
        // The mug has missed one frame; after a second it is still there,
        // after a third gone.
        tracker.update(&[], &mut out);
        tracker.update(&[object(Category::Mug, 0.03)], &mut out);
        assert_eq!((out[0].object_id, out[0].tracked), (1, true));
        for _ in 0..3 {
            tracker.update(&[], &mut out);
        }
        tracker.update(&[object(Category::Mug, 0.03)], &mut out);
        assert_eq!((out[0].object_id, out[0].tracked), (4, false));
    }

    #[test]
    fn smoothing_moves_part_way() {
        let mut tracker = Tracker::new(TrackerConfig {
            smoothing: 0.25,
            ..TrackerConfig::default()
        });
        let mut out = Vec::new();
        tracker.update(&[object(Category::Bowl, 0.0)], &mut out);
        let mut moved = object(Category::Bowl, 0.08);
        moved.pose.rotation = Mat3::rot_y(0.6);
        tracker.update(&[moved], &mut out);
        let pose = out[0].object.pose;
        assert!((pose.translation.x - 0.02).abs() < 1e-12);
        assert!((pose.rotation.angle_to(&Mat3::rot_y(0.2)) - 0.1).abs() < 1e-9);
    }
}
