//! Episodes to action-chunk records (record kind `action_chunks`, FORMAT.md;
//! the schema and builder are `records::chunks`).
//!
//! A chunk is what the tokenizer and the policy see: H consecutive actions
//! starting at one frame, normalized, scattered into the unified slots, with
//! masks saying which slots are real and which steps are padding past the
//! episode end (padding repeats the last action, so a model never sees a
//! jump to zero). Chunks are built and written in bounded blocks, so memory
//! does not grow with episode length.

use records::chunks::{ChunkBatchBuilder, ChunkRow, VideoFrame};
use records::slots::SlotTable;
use records::stats::Normalizer;

use crate::sources::Episode;

/// An episode mapped into the unified slots and normalized.
pub struct UnifiedEpisode<'a> {
    pub dataset: &'a str,
    pub embodiment: &'a str,
    pub fps: f64,
    pub episode: &'a Episode,
    /// S, the slot table's size.
    pub slots: usize,
    /// frames x S
    pub action: Vec<f32>,
    pub action_mask: Vec<bool>,
    /// frames x S (empty mask when the source has no state)
    pub state: Vec<f32>,
    pub state_mask: Vec<bool>,
}

fn scatter(
    data: &[f32],
    dim: usize,
    slots: &[Option<usize>],
    norm: Option<&Normalizer>,
    frames: usize,
    s: usize,
) -> (Vec<f32>, Vec<bool>) {
    let mut out = vec![0f32; frames * s];
    let mut mask = vec![false; s];
    if dim == 0 {
        return (out, mask);
    }
    for (d, slot) in slots.iter().enumerate() {
        let Some(slot) = *slot else { continue };
        mask[slot] = true;
        for f in 0..frames {
            let x = data[f * dim + d];
            out[f * s + slot] = match norm {
                Some(n) => n.normalize(slot, x),
                None => x,
            };
        }
    }
    (out, mask)
}

impl<'a> UnifiedEpisode<'a> {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        dataset: &'a str,
        embodiment: &'a str,
        fps: f64,
        table: SlotTable,
        episode: &'a Episode,
        action_slots: &[Option<usize>],
        state_slots: &[Option<usize>],
        action_norm: &Normalizer,
        state_norm: Option<&Normalizer>,
    ) -> Self {
        let n = episode.frames();
        let s = table.len();
        let (action, action_mask) = scatter(
            &episode.action,
            episode.action_dim,
            action_slots,
            Some(action_norm),
            n,
            s,
        );
        let (state, state_mask) = scatter(
            &episode.state,
            episode.state_dim,
            state_slots,
            state_norm,
            n,
            s,
        );
        UnifiedEpisode {
            dataset,
            embodiment,
            fps,
            episode,
            slots: s,
            action,
            action_mask,
            state,
            state_mask,
        }
    }

    /// Start frames of this episode's chunks.
    pub fn starts(&self, stride: usize) -> impl Iterator<Item = usize> {
        (0..self.episode.frames()).step_by(stride)
    }

    /// Append the chunk starting at frame `s` to `builder`: H actions from
    /// `s`, steps past the episode end repeating the last action (and marked
    /// invalid), the state, instruction and sub-task active at `s`, and each
    /// camera's frame at `s`. `scratch` is reused between calls.
    pub fn push_chunk(
        &self,
        builder: &mut ChunkBatchBuilder,
        horizon: usize,
        s: usize,
        scratch: &mut ChunkScratch,
    ) {
        let e = self.episode;
        let n = e.frames();
        let sl = self.slots;
        scratch.actions.clear();
        scratch.valid.clear();
        for t in 0..horizon {
            let f = (s + t).min(n - 1);
            scratch
                .actions
                .extend_from_slice(&self.action[f * sl..(f + 1) * sl]);
            scratch.valid.push(s + t < n);
        }
        let seg = e
            .segments
            .iter()
            .find(|g| g.start_frame <= s && s < g.end_frame);
        let video: Vec<VideoFrame> = e
            .videos
            .iter()
            .map(|v| v.frame_at(e.timestamps[s]))
            .collect();
        builder.push(&ChunkRow {
            dataset: self.dataset,
            episode_index: e.index,
            embodiment: self.embodiment,
            start_frame: s as i64,
            timestamp: e.timestamps[s],
            fps: self.fps as f32,
            actions: &scratch.actions,
            action_valid: &scratch.valid,
            action_mask: &self.action_mask,
            state: &self.state[s * sl..(s + 1) * sl],
            state_mask: &self.state_mask,
            instruction: &e.instructions[e.frame_instruction[s] as usize],
            subtask: seg.map(|g| g.text.as_str()),
            skill: seg.and_then(|g| g.skill.as_deref()),
            video: &video,
        });
    }
}

/// Buffers [`UnifiedEpisode::push_chunk`] reuses.
#[derive(Default)]
pub struct ChunkScratch {
    actions: Vec<f32>,
    valid: Vec<bool>,
}
