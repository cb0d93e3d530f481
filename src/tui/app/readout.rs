//! `,` and `.`: another token as the readout, the row the maps explain (FORMAT.md
//! `tokens/chunk_index`: one action of π0's 50-action chunk). The episode is the same file with
//! another readout: its timelines are computed again (a reduced recording serves the rows it
//! holds for that token, `steps/reduced`), its series, faithfulness and attention matrices
//! kept; a reload keeps the choice.

use super::*;

impl App {
    /// The next (`forward`) or previous readout of the open episode's choices
    /// ([`analysis::readout_choices`]).
    pub(super) fn switch_readout(&mut self, forward: bool) {
        let Some(idx) = self.current else { return };
        let ep = &self.entries[idx];
        let choices = analysis::readout_choices(ep);
        let n = choices.len();
        if n < 2 {
            self.say(
                "one readout in this episode: no action chunk to choose from (FORMAT.md \
                 tokens/chunk_index)",
            );
            return;
        }
        let cur = analysis::readout_of(ep);
        let next = match choices.iter().position(|&c| Some(c) == cur) {
            Some(p) if forward => (p + 1) % n,
            Some(p) => (p + n - 1) % n,
            None => 0,
        };
        let mut fresh = ep.clone();
        if let Some(t) = fresh.tokens.as_mut() {
            t.readout = choices[next];
        }
        let address = fresh.address.clone();
        let old = self.caches.remove(&address).unwrap_or_default();
        self.forget(&address);
        self.caches.insert(
            address,
            EpisodeCache {
                series: old.series,
                faith: old.faith,
                maps: old.maps,
                stamp: old.stamp,
                ..Default::default()
            },
        );
        let words = analysis::readout_words(&fresh).unwrap_or_default();
        self.entries[idx] = fresh;
        self.say(format!("readout: {words} (, .: another)"));
    }
}

/// A reloaded episode keeps the readout chosen for the one it replaces (where the token is
/// still there).
pub(super) fn carry_readout(old: &Episode, fresh: &mut Episode) {
    let (Some(o), Some(t)) = (old.tokens.as_ref(), fresh.tokens.as_mut()) else {
        return;
    };
    if o.readout != o.file_readout && o.readout < t.len() {
        t.readout = o.readout;
    }
}
