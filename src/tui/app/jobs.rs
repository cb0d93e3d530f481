//! The worker and the saver: what the screen shown needs, asked for where the app does not
//! hold it; the answers taken in as actions and kept in the episodes' caches.

use super::*;

impl App {
    /// Jobs sent to the worker or the saver whose answer has not come.
    pub fn pending_jobs(&self) -> usize {
        self.worker.pending() + self.saving.is_some() as usize
    }

    /// Whether a save (`s`) is still writing its files.
    pub fn saving(&self) -> bool {
        self.saving.is_some()
    }

    /// How long the event loop may sleep.
    pub fn idle_timeout(&self) -> Duration {
        if self.playback.playing {
            Duration::from_millis((1000.0 / self.playback.rate()).clamp(10.0, 100.0) as u64)
        } else if self.pending_jobs() > 0 {
            Duration::from_millis(30)
        } else {
            Duration::from_millis(250)
        }
    }

    /// Whether the screen is to be drawn again for a change of the app's own (a listed recording
    /// read again); asking clears it.
    pub fn take_redraw(&mut self) -> bool {
        std::mem::take(&mut self.redraw)
    }

    /// Takes in whatever the worker and the saver have finished, as actions
    /// ([`Action::Done`], [`Action::Saved`]). Returns whether anything changed.
    pub fn pump(&mut self) -> bool {
        let mut changed = false;
        if let Some(answer) = self.poll_save() {
            self.update(Action::Saved(answer));
            changed = true;
        }
        while let Some(d) = self.worker.try_recv() {
            self.update(Action::Done(Answer::new(d)));
            changed = true;
        }
        changed
    }

    /// Waits until the worker has answered every job (tests, benchmarks), up to `timeout`.
    pub fn settle(&mut self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        loop {
            self.pump();
            if self.pending_jobs() == 0 {
                return true;
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return false;
            }
            if let Some(d) = self
                .worker
                .recv_timeout(left.min(Duration::from_millis(50)))
            {
                self.update(Action::Done(Answer::new(d)));
            }
        }
    }

    /// Waits up to `timeout` for the save in flight (before quitting: its files are not cut
    /// off half written). `true` when none is left.
    pub fn wait_save(&mut self, timeout: Duration) -> bool {
        use std::sync::mpsc::RecvTimeoutError;
        let Some(rx) = &self.saving else {
            return true;
        };
        let answer = match rx.recv_timeout(timeout) {
            Ok(answer) => answer,
            Err(RecvTimeoutError::Timeout) => return false,
            Err(RecvTimeoutError::Disconnected) => Err(SaveError::Thread(STOPPED.into())),
        };
        self.update(Action::Saved(answer));
        true
    }

    /// The answer of the save in flight, if it came.
    pub(super) fn poll_save(&self) -> Option<Result<String, SaveError>> {
        use std::sync::mpsc::TryRecvError;
        match self.saving.as_ref()?.try_recv() {
            Ok(answer) => Some(answer),
            Err(TryRecvError::Empty) => None,
            Err(TryRecvError::Disconnected) => Some(Err(SaveError::Thread(STOPPED.into()))),
        }
    }

    // ----- requests to the worker -----

    /// What the screen shown needs now.
    pub(super) fn needs(&self) -> Vec<Need> {
        let Some(ctx) = self.ctx() else {
            return Vec::new();
        };
        if ctx.episode.layout.is_none() {
            // Nothing to compute; the frames still follow the step.
            return match self.screen() {
                Screen::Inspect => {
                    let areas = self.areas();
                    self.inspect
                        .needs(&ctx, &areas, self.has_picker)
                        .into_iter()
                        .filter(|n| matches!(n, Need::Frame(..)))
                        .collect()
                }
                _ => Vec::new(),
            };
        }
        match self.screen() {
            Screen::Browser => Vec::new(),
            Screen::Inspect => self.inspect.needs(&ctx, &self.areas(), self.has_picker),
            Screen::Compare => self.compare.needs(&ctx),
            Screen::Attention | Screen::Grid => self.attention.needs(&ctx),
            Screen::Pair => self.pair.needs(&ctx, self.pair_ctx().as_ref()),
        }
    }

    /// Asks the worker for what the screen shown needs and the app does not hold.
    pub(super) fn request(&mut self) {
        let Some(ep) = self.episode().cloned() else {
            return;
        };
        let pair = self.pair_episode().cloned();
        let step = self.playback.step;
        let needs = self.needs();
        let gen = self.worker.generation.load(Ordering::Relaxed);
        let mut jobs = Vec::new();
        for need in needs {
            match need {
                Need::Timeline {
                    pair: of_pair,
                    target,
                    params,
                } => {
                    let Some(ep) = (if of_pair { pair.as_ref() } else { Some(&ep) }) else {
                        continue;
                    };
                    let cache = self.caches.entry(ep.address.clone()).or_default();
                    let key = (target.clone(), params);
                    if let std::collections::hash_map::Entry::Vacant(v) = cache.timelines.entry(key)
                    {
                        v.insert(TimelineState::Queued);
                        jobs.push(Job::Timeline {
                            ep: ep.clone(),
                            target,
                            params,
                        });
                    }
                }
                Need::StepMaps(s) => {
                    let cache = self.caches.entry(ep.address.clone()).or_default();
                    if let std::collections::hash_map::Entry::Vacant(v) = cache.maps.entry(s) {
                        v.insert(MapsState::Pending);
                        jobs.push(Job::StepMaps {
                            ep: ep.clone(),
                            step: s,
                        });
                    }
                }
                Need::Frame(key, overlay) => {
                    let cache = self.caches.entry(ep.address.clone()).or_default();
                    if !cache.frames.contains_key(&key) {
                        cache.frames.insert(key.clone(), FrameState::Pending);
                        jobs.push(Job::Frame {
                            ep: ep.clone(),
                            key,
                            overlay,
                            generation: gen,
                        });
                    }
                }
            }
        }
        let cache = self.caches.entry(ep.address.clone()).or_default();
        // Keep a few steps' maps around the cursor.
        if cache.maps.len() > 24 {
            cache.maps.retain(|&k, _| k + 8 >= step && k <= step + 8);
        }
        // Drop frames far from the cursor.
        if cache.frames.len() > 160 {
            cache.frames.retain(|k, v| {
                matches!(v, FrameState::Pending)
                    || (k.step + 4 >= step && k.step <= step + 2 * PREFETCH)
            });
        }
        for job in jobs {
            self.worker.send(job);
        }
    }

    // ----- results -----

    pub(super) fn accept(&mut self, d: Done) {
        let address = d.address().to_string();
        let Some(ep) = self.entries.iter().find(|e| e.address == address).cloned() else {
            return;
        };
        let Some(cache) = self.caches.get_mut(&address) else {
            return;
        };
        let mut again = false;
        match d {
            Done::Progress {
                key, done, total, ..
            } => {
                if let Some(s) = cache.timelines.get_mut(&key) {
                    if !matches!(s, TimelineState::Ready(_) | TimelineState::Failed(_)) {
                        *s = TimelineState::Computing { done, total };
                    }
                }
            }
            Done::Timeline { generation, .. } if generation != self.worker.reloads.of(&address) => {
                // Computed for the episode before a reload or another readout: asked again.
            }
            Done::Timeline { key, result, .. } => match result {
                Ok(timeline) => {
                    if self.choice.sinks_out && cache.sinks.is_none() {
                        cache.sinks = Some(crate::tui::state::SinksOut::of(&ep));
                    }
                    derive(&ep, cache, &key, &timeline);
                    cache.timelines.insert(key, TimelineState::Ready(timeline));
                    again = self.inspect.overlay.on;
                }
                Err(e) => {
                    cache.timelines.insert(key, TimelineState::Failed(e));
                }
            },
            Done::Series {
                series,
                errors,
                faith,
                ..
            } => {
                cache.series = SeriesState::Ready { series, errors };
                // Shares already derived gain their FiLM line.
                for ((target, _), lines) in cache.shares.iter_mut() {
                    if lines.film.is_none() {
                        lines.film = faith
                            .film(target)
                            .filter(|f| f.len() == lines.values.nrows())
                            .map(<[f64]>::to_vec);
                    }
                }
                cache.faith = Some(faith);
            }
            Done::StepMaps { step, result, .. } => {
                let state = match result {
                    Ok(m) => MapsState::Ready(m),
                    Err(e) => MapsState::Failed(e),
                };
                cache.maps.insert(step, state);
            }
            Done::Frame { key, result, .. } => match result {
                None => {
                    cache.frames.remove(&key);
                    // Still wanted? Ask again.
                    let step = self.playback.step;
                    again = key.step >= step && key.step <= step + PREFETCH;
                }
                Some(Ok(p)) => {
                    cache.frames.insert(key, FrameState::Ready(p));
                }
                Some(Err(e)) => {
                    cache.frames.insert(key, FrameState::Failed(e));
                }
            },
            Done::Skipped { .. } => {}
        }
        if again {
            self.request();
        }
    }
}

/// Heatmaps and shares of a fresh timeline, for both normalisations and kinds of rows, so that
/// drawing only looks up.
fn derive(ep: &Episode, cache: &mut EpisodeCache, key: &TimelineKey, timeline: &Timeline) {
    for norm in Normalisation::ALL {
        for rows in [Rows::Tokens, Rows::Groups] {
            cache.heatmaps.insert(
                (key.clone(), norm, rows),
                Heatmap::new(ep, timeline, norm, rows),
            );
        }
    }
    if let Some(lines) = ShareLines::new(ep, timeline) {
        let film = cache
            .faith
            .as_ref()
            .and_then(|f| f.film(&key.0))
            .map(<[f64]>::to_vec);
        cache
            .shares
            .insert(key.clone(), lines.with_film(film.clone()));
        if let Some(s) = &mut cache.sinks {
            s.derive(ep, key, timeline, film);
        }
    }
}
