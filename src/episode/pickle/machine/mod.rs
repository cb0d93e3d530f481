//! The stack machine: every opcode of protocols 0 to 5, over an arena of objects, then the
//! arena turned into a [`Value`] tree.
//!
//! Objects the pickle builds live in an arena and are referred to by index, so the stack, the
//! memo and containers share them for free (a multi-megabyte array is never copied by `DUP`,
//! `GET` or `APPEND`), and mutation after memoization (`EMPTY_LIST`, `BINPUT`, `APPENDS`)
//! behaves as in Python. Small immutable values (None, bools, ints, floats) sit in the stack
//! items themselves. Byte strings and str stay borrowed from the input until the tree is built.
//!
//! The files: this one holds the machine's state (stack, marks, memo, arena) and how values
//! are pushed; `input` reads the bytes; `opcodes` is the loop over every opcode; `allowed` is
//! the security boundary, everything a pickle may name and rebuild (the globals allowed, what
//! calling each does, BUILD), reviewable alone; `tree` turns the arena into the [`Value`] tree.

mod allowed;
mod input;
mod opcodes;
mod tree;

use std::borrow::Cow;
use std::collections::{HashMap, HashSet};
use std::mem::size_of;

use super::budget::Budget;
use super::numpy::{DecodeError, DtypeSpec};
use super::text::{self, Int, TextError};
use super::value::{NdArray, Value};
use super::{Limits, PickleError};

use allowed::Global;
use opcodes::opname;
use tree::Builder;

/// Makes room for `extra` more elements in `v`, charging the growth first.
fn reserve<T>(
    v: &mut Vec<T>,
    extra: usize,
    budget: &mut Budget,
    what: &str,
) -> Result<(), PickleError> {
    let need = v.len().saturating_add(extra);
    if need > v.capacity() {
        let new_cap = need.max(v.capacity().saturating_mul(2)).max(4);
        budget.charge(
            (new_cap - v.capacity()).saturating_mul(size_of::<T>()),
            what,
        )?;
        v.reserve_exact(new_cap - v.len());
    }
    Ok(())
}

/// A stack item: small immutable values inline, everything else an index into the arena.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Item {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Obj(usize),
}

/// An object in the arena.
#[derive(Debug)]
enum Obj<'a> {
    BigInt(String),
    Str(Cow<'a, str>),
    /// `bytes` and `bytearray`.
    Bytes(Cow<'a, [u8]>),
    List(Vec<Item>),
    Tuple(Vec<Item>),
    Dict(Vec<(Item, Item)>),
    Set(Vec<Item>),
    FrozenSet(Vec<Item>),
    Global(Global),
    Dtype(Box<DtypeSpec>),
    /// What `_reconstruct` returns: an ndarray waiting for its state (BUILD).
    NewArray,
    Array(Box<NdArray>),
}

impl Obj<'_> {
    fn type_name(&self) -> &'static str {
        match self {
            Obj::BigInt(_) => "int",
            Obj::Str(_) => "str",
            Obj::Bytes(_) => "bytes",
            Obj::List(_) => "list",
            Obj::Tuple(_) => "tuple",
            Obj::Dict(_) => "dict",
            Obj::Set(_) => "set",
            Obj::FrozenSet(_) => "frozenset",
            Obj::Global(_) => "class or function",
            Obj::Dtype(_) => "numpy.dtype",
            Obj::NewArray | Obj::Array(_) => "numpy.ndarray",
        }
    }
}

/// The highest protocol this machine reads.
pub(crate) const HIGHEST_PROTOCOL: u8 = 5;

struct Machine<'a> {
    input: &'a [u8],
    pos: usize,
    /// The opcode being run and where it starts.
    op: u8,
    at: usize,
    limits: Limits,
    budget: Budget,
    stack: Vec<Item>,
    marks: Vec<usize>,
    memo: HashMap<u64, Item>,
    arena: Vec<Obj<'a>>,
}

type R<T> = Result<T, PickleError>;

/// Runs the machine over `input` and builds the tree of what STOP returns.
pub(crate) fn run(input: &[u8], limits: Limits) -> R<Value> {
    let mut m = Machine {
        input,
        pos: 0,
        op: 0,
        at: 0,
        limits,
        budget: Budget::new(limits.max_bytes),
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
        arena: Vec::new(),
    };
    let top = m.execute()?;
    let at = m.at;
    // The machine's stack and memo are not needed any more: free them before building.
    drop(std::mem::take(&mut m.stack));
    drop(std::mem::take(&mut m.memo));
    let mut b = Builder {
        arena: &m.arena,
        budget: &mut m.budget,
        at,
        max_depth: limits.max_depth,
        open: HashSet::new(),
    };
    b.value(top)
}

impl<'a> Machine<'a> {
    // ----- errors -----

    pub(super) fn malformed(&self, message: impl Into<String>) -> PickleError {
        PickleError::Malformed {
            offset: self.at,
            opcode: opname(self.op),
            message: message.into(),
        }
    }

    pub(super) fn refused(&self, what: impl Into<String>) -> PickleError {
        PickleError::Refused {
            offset: self.at,
            what: what.into(),
        }
    }

    pub(super) fn text_error(&self, e: TextError) -> PickleError {
        match e {
            TextError::Invalid(m) => self.malformed(m),
            TextError::TooManyDigits(d) => PickleError::TooLarge {
                offset: self.at,
                what: "an integer".into(),
                needed: d as u128,
                limit: text::MAX_INT_DIGITS as u128,
                unit: "decimal digits",
            },
        }
    }

    pub(super) fn decode_error(&self, e: DecodeError) -> PickleError {
        match e {
            DecodeError::Bad(m) => self.malformed(m),
            DecodeError::Budget(e) => e,
        }
    }

    // ----- the stack -----

    pub(super) fn push(&mut self, it: Item) -> R<()> {
        reserve(&mut self.stack, 1, &mut self.budget, "the stack")?;
        self.stack.push(it);
        Ok(())
    }

    pub(super) fn new_obj(&mut self, o: Obj<'a>, heap: usize) -> R<Item> {
        self.budget.charge(heap, "an object")?;
        reserve(&mut self.arena, 1, &mut self.budget, "the objects")?;
        self.arena.push(o);
        Ok(Item::Obj(self.arena.len() - 1))
    }

    pub(super) fn push_obj(&mut self, o: Obj<'a>, heap: usize) -> R<()> {
        let it = self.new_obj(o, heap)?;
        self.push(it)
    }

    pub(super) fn fence(&self) -> usize {
        self.marks.last().copied().unwrap_or(0)
    }

    pub(super) fn underflow(&self) -> PickleError {
        self.malformed(if self.marks.is_empty() {
            "stack underflow: the stack is empty"
        } else {
            "stack underflow: nothing on the stack above the last MARK"
        })
    }

    pub(super) fn pop(&mut self) -> R<Item> {
        if self.stack.len() <= self.fence() {
            return Err(self.underflow());
        }
        self.stack.pop().ok_or_else(|| self.underflow())
    }

    pub(super) fn peek(&self) -> R<Item> {
        if self.stack.len() <= self.fence() {
            return Err(self.underflow());
        }
        self.stack.last().copied().ok_or_else(|| self.underflow())
    }

    /// Everything above the last MARK, which is removed.
    pub(super) fn pop_mark(&mut self) -> R<Vec<Item>> {
        let m = self
            .marks
            .pop()
            .ok_or_else(|| self.malformed("no MARK on the stack"))?;
        let m = m.min(self.stack.len());
        self.budget.charge(
            (self.stack.len() - m).saturating_mul(size_of::<Item>()),
            "a container",
        )?;
        Ok(self.stack.split_off(m))
    }

    pub(super) fn obj(&self, it: Item) -> Option<&Obj<'a>> {
        match it {
            Item::Obj(id) => self.arena.get(id),
            _ => None,
        }
    }

    pub(super) fn type_name(&self, it: Item) -> &'static str {
        match it {
            Item::None => "None",
            Item::Bool(_) => "bool",
            Item::Int(_) => "int",
            Item::Float(_) => "float",
            Item::Obj(_) => self.obj(it).map_or("object", Obj::type_name),
        }
    }

    pub(super) fn str_of(&self, it: Item) -> Option<&str> {
        match self.obj(it)? {
            Obj::Str(s) => Some(s),
            _ => None,
        }
    }

    /// The items of a list or tuple.
    pub(super) fn seq_of(&self, it: Item) -> Option<&[Item]> {
        match self.obj(it)? {
            Obj::List(v) | Obj::Tuple(v) => Some(v),
            _ => None,
        }
    }

    /// Runs `f` on raw bytes for array data: bytes, bytearray, or a str of Latin-1
    /// characters (what `encoding='latin1'` makes of a Python 2 str; converting it is
    /// charged).
    pub(super) fn with_raw<T>(
        &mut self,
        it: Item,
        what: &str,
        f: impl FnOnce(&[u8], &mut Budget) -> Result<T, DecodeError>,
    ) -> R<T> {
        let Machine { arena, budget, .. } = &mut *self;
        let r = match it {
            Item::Obj(id) => match arena.get(id) {
                Some(Obj::Bytes(b)) => Some(f(b, budget)),
                Some(Obj::Str(s)) => match budget.charge(s.len(), "converting a str to bytes") {
                    Err(e) => Some(Err(DecodeError::Budget(e))),
                    Ok(()) => latin1(s).map(|raw| f(&raw, budget)),
                },
                _ => None,
            },
            _ => None,
        };
        match r {
            Some(r) => r.map_err(|e| self.decode_error(e)),
            None => Err(self.malformed(format!(
                "{what} must be bytes, found a {}",
                self.type_name(it)
            ))),
        }
    }

    /// The items of a tuple or list argument, copied (and charged).
    pub(super) fn args_of(&mut self, it: Item, what: &str) -> R<Vec<Item>> {
        let n = self.seq_of(it).map(<[Item]>::len);
        match n {
            Some(n) => {
                self.budget
                    .charge(n.saturating_mul(size_of::<Item>()), "arguments")?;
                Ok(self.seq_of(it).map(<[Item]>::to_vec).unwrap_or_default())
            }
            None => Err(self.malformed(format!(
                "{what} must be a tuple, found a {}",
                self.type_name(it)
            ))),
        }
    }

    pub(super) fn int_of(&self, it: Item) -> Option<i64> {
        match it {
            Item::Int(i) => Some(i),
            Item::Bool(b) => Some(i64::from(b)),
            _ => None,
        }
    }

    // ----- the memo -----

    pub(super) fn memo_get(&self, idx: u64) -> R<Item> {
        self.memo.get(&idx).copied().ok_or_else(|| {
            self.malformed(format!(
                "memo reference {idx} to nothing (the memo holds {} entries)",
                self.memo.len()
            ))
        })
    }

    pub(super) fn memo_put(&mut self, idx: u64) -> R<()> {
        let top = self.peek()?;
        if !self.memo.contains_key(&idx) {
            if self.memo.len() >= self.limits.max_memo {
                return Err(PickleError::TooLarge {
                    offset: self.at,
                    what: "the memo".into(),
                    needed: self.memo.len() as u128 + 1,
                    limit: self.limits.max_memo as u128,
                    unit: "memo entries",
                });
            }
            if self.memo.len() == self.memo.capacity() {
                // A hash table doubles; count its entries and control bytes generously.
                let grow = self.memo.capacity().max(4).saturating_mul(3);
                self.budget.charge(
                    grow.saturating_mul(size_of::<(u64, Item)>() + 1),
                    "the memo",
                )?;
            }
        }
        self.memo.insert(idx, top);
        Ok(())
    }

    pub(super) fn line_index(&mut self, what: &str) -> R<u64> {
        let line = self.line(what)?;
        match text::parse_int(line) {
            Ok(Int::Small(i)) if i >= 0 => Ok(i as u64),
            _ => Err(self.malformed(format!(
                "memo index {:?} is not a non-negative integer",
                text::lossy(line)
            ))),
        }
    }

    // ----- values -----

    pub(super) fn push_int(&mut self, i: Int) -> R<()> {
        match i {
            Int::Small(i) => self.push(Item::Int(i)),
            Int::Big(s) => {
                let n = s.len();
                self.push_obj(Obj::BigInt(s), n)
            }
        }
    }

    pub(super) fn push_str_bytes(&mut self, b: &'a [u8]) -> R<()> {
        match std::str::from_utf8(b) {
            Ok(s) => self.push_obj(Obj::Str(Cow::Borrowed(s)), 0),
            Err(e) => Err(self.malformed(format!(
                "string is not valid UTF-8 at its byte {} (lone surrogates are not supported)",
                e.valid_up_to()
            ))),
        }
    }

    /// A Python 2 `str` (STRING opcodes): str when ASCII, as Python 3 loads it by default,
    /// bytes otherwise.
    pub(super) fn push_py2_str(&mut self, b: Cow<'a, [u8]>) -> R<()> {
        let heap = match &b {
            Cow::Owned(v) => v.len(),
            Cow::Borrowed(_) => 0,
        };
        if b.is_ascii() {
            let s = match b {
                Cow::Borrowed(b) => Cow::Borrowed(std::str::from_utf8(b).unwrap_or_default()),
                Cow::Owned(v) => Cow::Owned(String::from_utf8(v).unwrap_or_default()),
            };
            self.push_obj(Obj::Str(s), heap)
        } else {
            self.push_obj(Obj::Bytes(b), heap)
        }
    }
}

fn arena_mut<'s, 'a>(arena: &'s mut [Obj<'a>], it: Item) -> Option<&'s mut Obj<'a>> {
    match it {
        Item::Obj(id) => arena.get_mut(id),
        _ => None,
    }
}

/// A str's Latin-1 bytes, when every character is below U+0100.
fn latin1(s: &str) -> Option<Vec<u8>> {
    s.chars().map(|c| u8::try_from(u32::from(c)).ok()).collect()
}
