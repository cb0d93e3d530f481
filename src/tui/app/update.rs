//! `update(action)`: the one way the app changes. What is the app's own (steps, playback, the
//! relevancy parameters, which screen, opening, pairing, saving, reloading) is applied here;
//! the rest is handed to the screen whose section the action is in.

use super::*;

impl App {
    // ----- update -----

    /// Applies one action: the one way the state changes.
    pub fn update(&mut self, action: Action) {
        use Action as A;
        // What does not come from the user: time, the terminal, the threads' answers.
        match action {
            A::Tick(now) => return self.on_tick(now),
            A::Resize(w, h) => {
                self.area = Rect::new(0, 0, w, h);
                return self.request();
            }
            A::Done(answer) => return self.accept(answer.into_inner()),
            A::Saved(answer) => return self.save_done(answer),
            _ => {}
        }
        if let Some(why) = self.unavailable(&action) {
            self.say(why);
            return;
        }
        let max = Help::scroll_max(&self.keymap, &self.graphics.lines(), self.area);
        if !self.help.update(&action, max) {
            let effect = self.apply(action);
            if let Some(e) = effect {
                self.effect(e);
            }
        }
        // The pair screen's steps run to the longer episode's end; anywhere else, to the open
        // one's.
        self.playback.step = self.playback.step.min(self.last_step());
        self.request();
    }

    /// An action of the app's own, or handed to the screen whose section it is in.
    pub(super) fn apply(&mut self, action: Action) -> Option<Effect> {
        use Action as A;
        let ep = self.current.and_then(|i| self.entries.get(i));
        match action {
            A::Quit | A::QuitNow => {
                self.should_quit = true;
                if self.saving.is_some() {
                    // The loop waits for the files before it leaves.
                    self.say("finishing the save before quitting ...");
                }
            }
            A::Back => return self.back(),
            A::Save => self.save(),
            A::Reload => self.reload(),
            A::SetParams(p) => self.choice.params = p,
            // Screens.
            A::Browser => {
                self.screen = Screen::Browser;
                self.help.open = false;
            }
            A::Compare => self.screen = Screen::Compare,
            A::Attention => self.screen = Screen::Attention,
            A::Grid => self.screen = Screen::Grid,
            A::Pair => {
                let cur = self.current.unwrap_or(0);
                if self.entries.len() == 2 {
                    return Some(Effect::PairWith(1 - cur.min(1)));
                }
                self.browser.pick_pair();
                self.screen = Screen::Browser;
                self.say("pick the episode to pair with (enter); esc: back");
            }
            // Focus and scrolling, shared by the screens.
            A::FocusNext | A::FocusPrev => {
                let order = Panel::ORDER;
                let i = order
                    .iter()
                    .position(|p| *p == self.choice.focus)
                    .unwrap_or(0);
                let n = order.len();
                self.choice.focus = if action == A::FocusNext {
                    order[(i + 1) % n]
                } else {
                    order[(i + n - 1) % n]
                };
            }
            A::Focus(p) => self.choice.focus = p,
            A::RowsUp | A::RowsDown => {
                let p = screens::scrolled_panel(self.screen(), self.choice.focus)?;
                let max = match self.ctx() {
                    Some(ctx) => screens::scroll_max(&ctx, &self.areas(), p),
                    None => 0,
                };
                let cur = self.scroll_of(p).min(max);
                let next = if action == A::RowsDown {
                    (cur + 1).min(max)
                } else {
                    cur.saturating_sub(1)
                };
                self.choice.scroll.insert(p, next);
            }
            // Steps and playback.
            A::StepPrev => self.set_step(self.playback.step.saturating_sub(1)),
            A::StepNext => self.set_step(self.playback.step.saturating_add(1)),
            A::StepBack10 => self.set_step(self.playback.step.saturating_sub(10)),
            A::StepForward10 => self.set_step(self.playback.step.saturating_add(10)),
            A::First => self.set_step(0),
            A::Last => self.set_step(self.last_step()),
            A::ClickStep(s, panel) => {
                self.set_step(s);
                if let Some(p) = panel {
                    self.choice.focus = p;
                }
            }
            A::Digit(d) => {
                if self.playback.jump.len() < 9 {
                    self.playback.jump.push(char::from(b'0' + d.min(9)));
                }
            }
            A::JumpErase => {
                self.playback.jump.pop();
            }
            A::JumpCommit => {
                let target = self.playback.jump.parse::<usize>().unwrap_or(0);
                self.playback.jump.clear();
                self.set_step(target);
            }
            A::PlayPause => {
                self.playback.playing = !self.playback.playing;
                if self.playback.playing && self.playback.step >= self.last_step() {
                    self.set_step(0);
                    self.playback.playing = true;
                }
                self.playback.anchor = None;
            }
            A::Faster => {
                self.playback.rate = (self.playback.rate + 1).min(RATES.len() - 1);
                self.playback.anchor = None;
            }
            A::Slower => {
                self.playback.rate = self.playback.rate.saturating_sub(1);
                self.playback.anchor = None;
            }
            A::FirstSuccess => {
                if let Some(s) = ep.and_then(|e| e.first_success()) {
                    self.set_step(s);
                }
            }
            A::NextChange | A::PrevChange => {
                let big = self
                    .focused_target()
                    .and_then(|t| self.ready_timeline(&t).cloned())
                    .map(|tl| analysis::big_changes(&tl))
                    .unwrap_or_default();
                let cur = self.playback.step;
                let to = if action == A::NextChange {
                    big.iter().copied().find(|&s| s > cur)
                } else {
                    big.iter().rev().copied().find(|&s| s < cur)
                };
                match to {
                    Some(s) => self.set_step(s),
                    None => self.say(if action == A::NextChange {
                        "no later step where the readout row changes much"
                    } else {
                        "no earlier step where the readout row changes much"
                    }),
                }
            }
            // The relevancy parameters, shared by the screens.
            A::MethodNext | A::MethodPrev => {
                let all = ep.map(analysis::methods).unwrap_or_default();
                let p = &mut self.choice.params;
                p.method = screens::cycle(&all, p.method, action == A::MethodNext);
            }
            A::HeadsNext => {
                let p = &mut self.choice.params;
                p.heads = screens::cycle(&Heads::ALL, p.heads, true);
            }
            A::StartLayerNext | A::StartLayerPrev | A::MethodLayerNext | A::MethodLayerPrev => {
                let layers = self.stack().map(|s| s.layers as i64).unwrap_or(1);
                let p = &mut self.choice.params;
                let start = matches!(action, A::StartLayerNext | A::StartLayerPrev);
                let layer = if start {
                    &mut p.start_layer
                } else {
                    &mut p.layer
                };
                let cur = if *layer < 0 { layers + *layer } else { *layer };
                *layer = if matches!(action, A::StartLayerNext | A::MethodLayerNext) {
                    (cur + 1).min(layers - 1)
                } else {
                    (cur - 1).max(0)
                };
            }
            A::FusionNext => {
                let p = &mut self.choice.params;
                p.fusion = screens::cycle(&crate::relevancy::Fusion::ALL, p.fusion, true);
            }
            A::NormToggle => self.choice.norm = self.choice.norm.toggled(),
            A::BinToggle => self.choice.columns = self.choice.columns.toggled(),
            A::ExpandToggle => self.choice.every_token = !self.choice.every_token,
            A::SinksToggle => self.toggle_sinks(),
            A::ReadoutNext => self.switch_readout(true),
            A::ReadoutPrev => self.switch_readout(false),
            // The comparison's.
            A::FaithStrategyNext | A::FaithMeasureNext => {
                let axis = if action == A::FaithStrategyNext {
                    FaithAxis::Strategy
                } else {
                    FaithAxis::Measure
                };
                self.faith_next(axis);
            }
            A::TargetNext | A::FaithToggle => {
                let targets = self.main_targets().len();
                let shown = self.screen == Screen::Compare;
                return self.compare.update(&action, targets, shown);
            }
            // The inspect screen's camera section.
            A::OverlayToggle | A::OverlayNext | A::OverlayScale => {
                self.inspect.update(&action, ep?);
            }
            // The attention screens'.
            A::StackNext | A::LayerPrev | A::LayerNext | A::HeadPrev | A::HeadNext | A::OpenMap => {
                return self.attention.update(&action, ep?)
            }
            // The browser's.
            A::Up
            | A::Down
            | A::Select(_)
            | A::Open
            | A::Filter
            | A::Type(_)
            | A::Erase
            | A::EndTyping
            | A::SuccessFilter => return self.browser.update(&action, &self.entries),
            // The help's (handled before), and the internal ones (handled in `update`).
            A::Help
            | A::ScrollUp
            | A::ScrollDown
            | A::Tick(_)
            | A::Resize(..)
            | A::Done(_)
            | A::Saved(_) => {}
        }
        None
    }

    /// What a screen's update asks of the app.
    pub(super) fn effect(&mut self, e: Effect) {
        match e {
            Effect::Show(s) => self.screen = s,
            Effect::Open(i) => self.open(i),
            Effect::PairWith(i) => self.pair_with(i),
            Effect::Say(m) => self.say(m),
        }
    }

    /// Esc: cancel a jump, leave a sub-screen, clear the filter, go back to the open episode
    /// (the help closed it before). Never quits (q does).
    pub(super) fn back(&mut self) -> Option<Effect> {
        if !self.playback.jump.is_empty() {
            self.playback.jump.clear();
            return None;
        }
        match self.screen() {
            Screen::Compare | Screen::Attention | Screen::Grid | Screen::Pair => {
                Some(Effect::Show(Screen::Inspect))
            }
            Screen::Browser => self.browser.back(&self.entries, self.current.is_some()),
            Screen::Inspect => Some(Effect::Say("esc goes back; q quits")),
        }
    }

    /// Playback, status expiry and the open file's watch, at `now`.
    pub(super) fn on_tick(&mut self, now: Instant) {
        if let Some(at) = self.status.at {
            if now.duration_since(at) > STATUS_FOR && !self.status.stale {
                self.status.text = None;
                self.status.at = None;
            }
        }
        // A recording still being written: followed, its new steps read as they come.
        if self.episode().is_some_and(follows)
            && self
                .followed_at
                .is_none_or(|t| now.duration_since(t) >= FOLLOW_EVERY)
        {
            self.followed_at = Some(now);
            self.follow(now);
        }
        // The browser's other recordings still being written: their step counts and marks.
        if self
            .listed_at
            .is_none_or(|t| now.duration_since(t) >= LISTED_EVERY)
        {
            self.listed_at = Some(now);
            self.refresh_listed();
        }
        // Every two seconds: has the open episode's file changed on disk? Said at once (and
        // until reloaded), before a read fails on it.
        if self
            .watched_at
            .is_none_or(|t| now.duration_since(t) >= WATCH_EVERY)
        {
            self.watched_at = Some(now);
            if let Some(ep) = self.episode().filter(|e| !follows(e)) {
                let then = self.caches.get(&ep.address).and_then(|c| c.stamp);
                let changed = then.is_some() && crate::episode::stamp(&ep.path) != then;
                if changed && !self.status.stale {
                    let msg = format!("{} changed on disk: r to reload", ep.address);
                    self.status.stale = true;
                    self.say(msg);
                }
            }
        }
        if self.playback.playing {
            let (t0, s0) = *self
                .playback
                .anchor
                .get_or_insert((now, self.playback.step));
            let adv = (now.duration_since(t0).as_secs_f64() * self.playback.rate()) as usize;
            let target = (s0 + adv).min(self.last_step());
            if target != self.playback.step {
                self.move_to(target);
            }
            if target >= self.last_step() {
                self.playback.playing = false;
                self.playback.anchor = None;
            }
        }
    }

    /// Puts `msg` on the status line.
    /// `S` / `D`: the open episode's faithfulness numbers under its next strategy or measure
    /// (kept for the episodes opened or reloaded after), read again off the UI thread.
    fn faith_next(&mut self, axis: FaithAxis) {
        let Some(i) = self.current else { return };
        let Some(f) = self.entries[i].faithfulness.as_mut() else {
            return;
        };
        let Some(name) = f.choose_next(axis).map(str::to_string) else {
            let one = match axis {
                FaithAxis::Strategy => f.strategies.first(),
                FaithAxis::Measure => f.measures.first(),
            };
            let msg = format!(
                "this evaluation has one {}: {}",
                axis.name(),
                one.map_or("—", |s| s.as_str())
            );
            self.say(msg);
            return;
        };
        match axis {
            FaithAxis::Strategy => self.faith_pick.0 = Some(name),
            FaithAxis::Measure => self.faith_pick.1 = Some(name),
        }
        let (strategy, measure) = (f.strategies[0].clone(), f.measures[0].clone());
        let ep = self.entries[i].clone();
        if let Some(c) = self.caches.get_mut(&ep.address) {
            c.faith = None;
        }
        self.worker.send(Job::Series { ep });
        self.say(format!(
            "faithfulness by {measure}, {strategy} (S: next strategy, D: next measure)"
        ));
    }

    /// The strategy and measure picked with `S` / `D`, made entry `i`'s defaults where its
    /// evaluation has them.
    pub(super) fn apply_faith_pick(&mut self, i: usize) {
        let Some(f) = self
            .entries
            .get_mut(i)
            .and_then(|e| e.faithfulness.as_mut())
        else {
            return;
        };
        if let Some(s) = &self.faith_pick.0 {
            let _ = f.choose(FaithAxis::Strategy, s);
        }
        if let Some(m) = &self.faith_pick.1 {
            let _ = f.choose(FaithAxis::Measure, m);
        }
    }

    pub(super) fn say(&mut self, msg: impl Into<String>) {
        self.status.text = Some(msg.into());
        self.status.at = Some(Instant::now());
    }

    /// Moves the cursor and stops playback.
    pub(super) fn set_step(&mut self, s: usize) {
        self.playback.playing = false;
        self.playback.anchor = None;
        self.move_to(s);
    }

    /// Moves the cursor (playback goes on).
    pub(super) fn move_to(&mut self, s: usize) {
        self.playback.step = s.min(self.last_step());
        self.worker.generation.fetch_add(1, Ordering::Relaxed);
        self.request();
    }

    /// Opens entry `i` in the inspect screen.
    pub(super) fn open(&mut self, i: usize) {
        if i >= self.entries.len() {
            return;
        }
        self.current = Some(i);
        self.screen = Screen::Inspect;
        self.playback.step = 0;
        self.playback.jump.clear();
        self.playback.playing = false;
        self.compare.opened();
        self.attention.opened();
        self.inspect.opened();
        self.apply_faith_pick(i);
        let ep = self.entries[i].clone();
        if !self.caches.contains_key(&ep.address) {
            let cache = EpisodeCache {
                stamp: crate::episode::stamp(&ep.path),
                ..Default::default()
            };
            self.caches.insert(ep.address.clone(), cache);
            self.worker.send(Job::Series { ep });
        }
        self.request();
    }

    /// Shows entry `i` beside the open episode (the pair screen).
    pub(super) fn pair_with(&mut self, i: usize) {
        if Some(i) == self.current {
            self.say("that is the open episode: pick another");
            self.screen = Screen::Inspect;
            return;
        }
        if self.entries.get(i).is_some_and(|e| e.layout.is_none()) {
            self.say("that episode has no attention to compare");
            self.screen = Screen::Inspect;
            return;
        }
        self.pair.with = Some(i);
        self.screen = Screen::Pair;
        // The picker's prompt is done with: say what is paired instead.
        if let Some(ep) = self.entries.get(i) {
            let name = ep
                .address
                .rsplit('/')
                .next()
                .unwrap_or(&ep.address)
                .to_string();
            self.say(format!("B: {name}, aligned by step with A; esc: back"));
        }
        if let Some(ep) = self.entries.get(i) {
            if !self.caches.contains_key(&ep.address) {
                self.caches
                    .insert(ep.address.clone(), EpisodeCache::default());
            }
        }
    }

    pub(super) fn save(&mut self) {
        if self.saving.is_some() {
            self.say("still saving the last screen: one save at a time");
            return;
        }
        let Some(req) = self.save_request() else {
            return;
        };
        // Off the UI thread: the app keeps drawing and stepping while the files are written.
        let (tx, rx) = std::sync::mpsc::channel();
        let saver = self.saver.clone();
        let spawned = std::thread::Builder::new()
            .name("attnscope-save".into())
            .spawn(move || {
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| saver.save(&req)))
                    .unwrap_or_else(|p| {
                        Err(SaveError::Panicked(crate::tui::worker::panic_message(p)))
                    });
                let _ = tx.send(r);
            });
        match spawned {
            Ok(_) => {
                self.saving = Some(rx);
                self.say(format!("saving step {} ...", self.playback.step));
            }
            Err(e) => self.say(format!("save failed: cannot start a thread: {e}")),
        }
    }

    /// The save in flight has answered.
    pub(super) fn save_done(&mut self, answer: Result<String, SaveError>) {
        self.saving = None;
        self.say(match answer {
            Ok(m) => format!("saved: {m}"),
            Err(e) => format!("save failed: {e}"),
        });
    }

    pub(super) fn reload(&mut self) {
        let idx = match self.screen() {
            Screen::Browser => self.browser.selected_entry(),
            _ => self.current,
        };
        let Some(idx) = idx else {
            self.say("nothing to reload");
            return;
        };
        let address = self.entries[idx].address.clone();
        let fresh = match self.opener.open(&address) {
            Ok(eps) => {
                let j = eps
                    .iter()
                    .position(|e| e.address == address)
                    .or(if eps.is_empty() { None } else { Some(0) });
                j.and_then(|j| eps.into_iter().nth(j))
            }
            Err(e) => {
                self.say(format!("reload failed: {e}"));
                return;
            }
        };
        let Some(ep) = fresh else {
            self.say(format!("reload: {address} holds no episode now"));
            return;
        };
        let mut ep = ep;
        readout::carry_readout(&self.entries[idx], &mut ep);
        self.forget(&address);
        self.status.stale = false;
        self.entries[idx] = ep;
        self.browser.refilter(&self.entries);
        if self.current == Some(idx) {
            self.playback.step = self.playback.step.min(self.last_step());
            let ep = self.entries[idx].clone();
            let cache = EpisodeCache {
                stamp: crate::episode::stamp(&ep.path),
                ..Default::default()
            };
            self.caches.insert(ep.address.clone(), cache);
            self.worker.send(Job::Series { ep });
        }
        self.say(format!("reloaded {address}"));
    }

    /// The open recording is followed: when its file changed, it is read again (the steps it
    /// holds whole now), the cursor staying where it was, or at the last step if it was there;
    /// the status line says `recording: step 57`, and when the writer closed the file, that it
    /// is complete. A file that did not change: now and then, whether its writer is still there.
    fn follow(&mut self, now: Instant) {
        let Some(idx) = self.current else { return };
        let ep = self.entries[idx].clone();
        let then = self.caches.get(&ep.address).and_then(|c| c.stamp);
        let stamp = crate::episode::stamp(&ep.path);
        if stamp == then {
            let due = self
                .writer_at
                .is_none_or(|t| now.duration_since(t) >= WRITER_EVERY);
            if due && ep.is_live() {
                self.writer_at = Some(now);
                if self.entries[idx].notice_writer_gone() {
                    let line = views::format::completeness_line(&self.entries[idx]);
                    self.say(line.unwrap_or_default());
                }
            }
            return;
        }
        // (HDF5 shares a file open twice in a process, stale metadata and all: the old episode
        // lets go of it first.)
        ep.release();
        let fresh = match self.opener.open(&ep.address) {
            Ok(eps) => eps.into_iter().find(|e| e.address == ep.address),
            Err(_) => None, // in the middle of a write, say: the next look
        };
        let Some(mut fresh) = fresh else { return };
        readout::carry_readout(&ep, &mut fresh);
        if fresh.steps < ep.steps && !fresh.is_complete() {
            return; // a partial view: keep what is shown
        }
        let at_end = self.playback.step + 1 >= ep.steps;
        // What is shown of the steps there were stays on screen until the grown episode's own
        // comes (a grown file's earlier steps are the same bytes): the heatmaps (drawn blank past
        // their last step) and the decoded frames. The timelines are computed again.
        let kept = self.caches.get(&ep.address).map(|c| {
            let frames = c
                .frames
                .iter()
                .filter(|(k, f)| k.step < ep.steps && matches!(f, FrameState::Ready(_)))
                .map(|(k, f)| (k.clone(), f.clone()))
                .collect();
            (c.heatmaps.clone(), frames)
        });
        self.forget(&ep.address);
        self.status.stale = false;
        self.entries[idx] = fresh;
        self.apply_faith_pick(idx);
        self.browser.refilter(&self.entries);
        let fresh = self.entries[idx].clone();
        let (heatmaps, frames) = kept.unwrap_or_default();
        self.caches.insert(
            fresh.address.clone(),
            EpisodeCache {
                stamp,
                heatmaps,
                frames,
                ..Default::default()
            },
        );
        self.worker.send(Job::Series { ep: fresh.clone() });
        if at_end {
            self.playback.step = fresh.steps.saturating_sub(1);
        }
        self.playback.step = self.playback.step.min(self.last_step());
        self.request();
        if fresh.is_complete() {
            self.say(format!(
                "recording finished: {} steps, complete",
                fresh.steps
            ));
        } else if fresh.is_live() {
            self.say(format!("recording: step {}", fresh.steps.saturating_sub(1)));
        } else {
            self.say(views::format::completeness_line(&fresh).unwrap_or_default());
        }
    }

    /// The entries other than the open one whose writer may still be adding steps: each one
    /// whose file changed since it was last seen is read again (the steps it holds now, complete
    /// when its writer closed it); one whose file did not change, whether its writer is still
    /// there. A `stat` per such entry, a read only of those that changed.
    fn refresh_listed(&mut self) {
        let mut changed = false;
        for idx in 0..self.entries.len() {
            if Some(idx) == self.current || !follows(&self.entries[idx]) {
                continue;
            }
            let ep = &self.entries[idx];
            let stamp = crate::episode::stamp(&ep.path);
            let seen = self.listed.insert(ep.address.clone(), stamp);
            if seen.is_none() || seen == Some(stamp) {
                // First look (the entry was read just now, or is as it was): is its writer there?
                if ep.is_live() && seen.is_some() && self.entries[idx].notice_writer_gone() {
                    changed = true;
                }
                continue;
            }
            let address = ep.address.clone();
            ep.release();
            let fresh = match self.opener.open(&address) {
                Ok(eps) => eps.into_iter().find(|e| e.address == address),
                Err(_) => None, // in the middle of a write, say: the next look
            };
            let Some(fresh) = fresh else {
                self.listed.remove(&address);
                continue;
            };
            if fresh.steps < self.entries[idx].steps && !fresh.is_complete() {
                continue; // a partial view: keep what is listed
            }
            self.forget(&address);
            self.entries[idx] = fresh;
            changed = true;
        }
        if changed {
            self.browser.refilter(&self.entries);
            self.redraw = true;
        }
    }

    pub(super) fn forget(&mut self, address: &str) {
        self.worker.cache.forget(address);
        self.worker.reloads.bump(address);
        self.caches.remove(address);
    }

    /// What `s` saves now: the screen's target, parameters and attention choice.
    pub fn save_request(&self) -> Option<SaveRequest> {
        let ctx = self.ctx()?;
        let ep = ctx.episode;
        let target = if self.screen == Screen::Compare {
            self.compare.target_name(&ctx)
        } else {
            ctx.focused_target()
        };
        Some(SaveRequest {
            episode: ep.clone(),
            screen: self.screen,
            step: self.playback.step,
            target: target.filter(|t| !t.is_empty()),
            params: self.choice.params,
            norm: self.choice.norm,
            attention: self.attention.resolved(ep),
            cache: self.worker.cache.clone(),
        })
    }
}

/// Whether an episode is a recording its writer may still be adding steps to: one that did not
/// finish and was not closed by its writer (FORMAT.md, "Recordings that stopped").
fn follows(ep: &Episode) -> bool {
    ep.incomplete.as_ref().is_some_and(|i| !i.closed)
}
