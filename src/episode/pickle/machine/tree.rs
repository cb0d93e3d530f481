//! The arena turned into the [`Value`] tree.

use std::collections::{HashMap, HashSet};

use super::super::budget::Budget;
use super::super::numpy;
use super::super::value::Value;
use super::super::PickleError;
use super::{reserve, Item, Obj, R};

/// Turns arena objects into the [`Value`] tree, charging every node to the budget (so a small
/// pickle that refers to one big object many times is refused, not expanded), refusing cycles
/// and nesting past the limit, and merging duplicate dict keys and set elements as Python does.
pub(super) struct Builder<'m, 'a> {
    pub(super) arena: &'m [Obj<'a>],
    pub(super) budget: &'m mut Budget,
    pub(super) at: usize,
    pub(super) max_depth: usize,
    /// The containers being built: meeting one again is a cycle.
    pub(super) open: HashSet<usize>,
}

/// A container being built: its items are visited one at a time, without recursion (a tree
/// as deep as the limit must not overflow a thread's stack).
struct Frame<'m> {
    id: usize,
    kind: Kind<'m>,
    /// The next item (for a dict: keys and values alternate, `2 * pair + is_value`).
    next: usize,
    items: Vec<Value>,
    entries: Vec<(Value, Value)>,
    key: Option<Value>,
    index: HashMap<Vec<u8>, usize>,
}

enum Kind<'m> {
    List(&'m [Item]),
    Tuple(&'m [Item]),
    Set(&'m [Item]),
    Dict(&'m [(Item, Item)]),
}

/// What one arena item turns into: a finished value, or a container to fill.
enum Step<'m> {
    Done(Value),
    Open(Frame<'m>),
}

impl<'m> Builder<'m, '_> {
    /// The tree under `root`.
    pub(super) fn value(&mut self, root: Item) -> R<Value> {
        let mut frames: Vec<Frame<'m>> = Vec::new();
        let mut next = Some(root);
        loop {
            let mut done = None;
            if let Some(it) = next.take() {
                match self.step(it, frames.len())? {
                    Step::Done(v) => done = Some(v),
                    Step::Open(f) => {
                        reserve(&mut frames, 1, self.budget, "building the tree")?;
                        frames.push(f);
                    }
                }
            }
            loop {
                let Some(top) = frames.last_mut() else {
                    return done.ok_or_else(|| self.malformed("nothing was built"));
                };
                if let Some(v) = done.take() {
                    self.accept(top, v)?;
                }
                if let Some(it) = Self::next_item(top) {
                    next = Some(it);
                    break;
                }
                let Some(f) = frames.pop() else { break };
                self.open.remove(&f.id);
                done = Some(self.finish(f)?);
            }
        }
    }

    fn next_item(f: &mut Frame<'m>) -> Option<Item> {
        let i = f.next;
        let it = match f.kind {
            Kind::List(v) | Kind::Tuple(v) | Kind::Set(v) => v.get(i).copied(),
            Kind::Dict(p) => p
                .get(i / 2)
                .map(|&(k, v)| if i.is_multiple_of(2) { k } else { v }),
        };
        if it.is_some() {
            f.next += 1;
        }
        it
    }

    /// Takes the value just built for the item `f.next - 1` of `f`.
    fn accept(&mut self, f: &mut Frame<'m>, v: Value) -> R<()> {
        match f.kind {
            Kind::Dict(_) => match f.key.take() {
                None => f.key = Some(v),
                Some(k) => {
                    let key = self.key(&k)?;
                    match f.index.get(&key) {
                        Some(&i) => {
                            if let Some(slot) = f.entries.get_mut(i) {
                                slot.1 = v;
                            }
                        }
                        None => {
                            f.index.insert(key, f.entries.len());
                            f.entries.push((k, v));
                        }
                    }
                }
            },
            Kind::Set(_) => {
                let key = self.key(&v)?;
                if !f.index.contains_key(&key) {
                    f.index.insert(key, f.items.len());
                    f.items.push(v);
                }
            }
            Kind::List(_) | Kind::Tuple(_) => f.items.push(v),
        }
        Ok(())
    }

    fn finish(&mut self, f: Frame<'m>) -> R<Value> {
        Ok(match f.kind {
            Kind::List(_) => Value::List(f.items),
            Kind::Tuple(_) => Value::Tuple(f.items),
            Kind::Set(_) => Value::Set(f.items),
            Kind::Dict(_) => Value::Dict(f.entries),
        })
    }

    /// A leaf value, or a container to fill at nesting `depth`.
    fn step(&mut self, it: Item, depth: usize) -> R<Step<'m>> {
        let id = match it {
            Item::None => return Ok(Step::Done(Value::None)),
            Item::Bool(b) => return Ok(Step::Done(Value::Bool(b))),
            Item::Int(i) => return Ok(Step::Done(Value::Int(i))),
            Item::Float(x) => return Ok(Step::Done(Value::Float(x))),
            Item::Obj(id) => id,
        };
        let arena: &'m [Obj<'_>] = self.arena;
        let Some(obj) = arena.get(id) else {
            return Err(self.malformed("an object that does not exist"));
        };
        let kind = match obj {
            Obj::BigInt(s) => {
                self.budget.charge(s.len(), "a big int")?;
                return Ok(Step::Done(Value::BigInt(s.clone())));
            }
            Obj::Str(s) => {
                self.budget.charge(s.len(), "a str")?;
                return Ok(Step::Done(Value::Str(s.to_string())));
            }
            Obj::Bytes(b) => {
                self.budget.charge(b.len(), "a bytes object")?;
                return Ok(Step::Done(Value::Bytes(b.to_vec())));
            }
            Obj::Array(a) => {
                self.budget.charge(size_of_val(a.shape()), "an array")?;
                return Ok(Step::Done(Value::Array((**a).clone())));
            }
            Obj::Dtype(spec) => {
                let name = numpy::resolve(spec)
                    .map(|(d, _)| d.name())
                    .unwrap_or_else(|_| spec.descr.clone());
                self.budget.charge(name.len(), "a dtype")?;
                return Ok(Step::Done(Value::Str(name)));
            }
            Obj::NewArray => {
                return Err(self.malformed(
                    "an ndarray that never received its state (no BUILD after _reconstruct)",
                ))
            }
            Obj::Global(g) => {
                return Err(PickleError::Refused {
                    offset: self.at,
                    what: format!(
                        "a class or function ('{}') as a value is not supported",
                        g.name()
                    ),
                })
            }
            Obj::List(v) => Kind::List(v),
            Obj::Tuple(v) => Kind::Tuple(v),
            Obj::Set(v) | Obj::FrozenSet(v) => Kind::Set(v),
            Obj::Dict(p) => Kind::Dict(p),
        };
        if depth >= self.max_depth {
            return Err(PickleError::TooDeep {
                offset: self.at,
                limit: self.max_depth,
            });
        }
        if !self.open.insert(id) {
            return Err(self.malformed(
                "a container holds itself (a reference cycle), which a tree cannot represent",
            ));
        }
        let (n_items, n_entries) = match kind {
            Kind::List(v) | Kind::Tuple(v) | Kind::Set(v) => (v.len(), 0),
            Kind::Dict(p) => (0, p.len()),
        };
        self.budget.charge(
            n_items
                .saturating_mul(size_of::<Value>())
                .saturating_add(n_entries.saturating_mul(size_of::<(Value, Value)>()))
                .saturating_add(size_of::<Frame>()),
            "a container",
        )?;
        Ok(Step::Open(Frame {
            id,
            kind,
            next: 0,
            items: Vec::with_capacity(n_items),
            entries: Vec::with_capacity(n_entries),
            key: None,
            index: HashMap::new(),
        }))
    }

    fn malformed(&self, message: &str) -> PickleError {
        PickleError::Malformed {
            offset: self.at,
            opcode: "STOP",
            message: message.to_string(),
        }
    }

    /// A byte string equal for values Python's `==` and `hash` treat as the same key
    /// (`1`, `1.0` and `True` are one key), or a refusal for unhashable values.
    fn key(&mut self, v: &Value) -> R<Vec<u8>> {
        let mut out = Vec::new();
        key_bytes(v, &mut out).map_err(|t| PickleError::Malformed {
            offset: self.at,
            opcode: "STOP",
            message: format!("unhashable type '{t}' as a dict key or set element"),
        })?;
        self.budget.charge(
            out.capacity()
                .saturating_add(size_of::<(Vec<u8>, usize)>() * 3),
            "a dict key",
        )?;
        Ok(out)
    }
}

fn key_bytes(v: &Value, out: &mut Vec<u8>) -> Result<(), &'static str> {
    fn int(i: i64, out: &mut Vec<u8>) {
        out.push(1);
        out.extend_from_slice(&i.to_le_bytes());
    }
    fn sized(tag: u8, b: &[u8], out: &mut Vec<u8>) {
        out.push(tag);
        out.extend_from_slice(&(b.len() as u64).to_le_bytes());
        out.extend_from_slice(b);
    }
    match v {
        Value::None => out.push(0),
        Value::Bool(b) => int(i64::from(*b), out),
        Value::Int(i) => int(*i, out),
        Value::Float(x) => {
            // -2^63 <= x < 2^63 and integral: the same key as that int.
            if x.fract() == 0.0 && *x >= -9.223_372_036_854_776e18 && *x < 9.223_372_036_854_776e18
            {
                int(*x as i64, out);
            } else {
                out.push(2);
                out.extend_from_slice(&x.to_bits().to_le_bytes());
            }
        }
        Value::BigInt(s) => sized(3, s.as_bytes(), out),
        Value::Str(s) => sized(4, s.as_bytes(), out),
        Value::Bytes(b) => sized(5, b, out),
        Value::Tuple(items) => {
            out.push(6);
            out.extend_from_slice(&(items.len() as u64).to_le_bytes());
            for i in items {
                key_bytes(i, out)?;
            }
        }
        Value::Set(items) => {
            let mut keys = Vec::with_capacity(items.len());
            for i in items {
                let mut k = Vec::new();
                key_bytes(i, &mut k)?;
                keys.push(k);
            }
            keys.sort();
            out.push(7);
            out.extend_from_slice(&(keys.len() as u64).to_le_bytes());
            for k in keys {
                sized(8, &k, out);
            }
        }
        other => return Err(other.type_name()),
    }
    Ok(())
}
