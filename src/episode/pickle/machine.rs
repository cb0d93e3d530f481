//! The stack machine: every opcode of protocols 0 to 5, over an arena of objects, then the
//! arena turned into a [`Value`] tree.
//!
//! Objects the pickle builds live in an arena and are referred to by index, so the stack, the
//! memo and containers share them for free (a multi-megabyte array is never copied by `DUP`,
//! `GET` or `APPEND`), and mutation after memoization (`EMPTY_LIST`, `BINPUT`, `APPENDS`)
//! behaves as in Python. Small immutable values (None, bools, ints, floats) sit in the stack
//! items themselves. Byte strings and str stay borrowed from the input until the tree is built.

use std::borrow::Cow;
use std::collections::{HashMap, HashSet};
use std::mem::size_of;

use super::budget::Budget;
use super::numpy::{self, DecodeError, DtypeError, DtypeSpec, Scalar};
use super::text::{self, Int, TextError};
use super::value::{NdArray, Value};
use super::{Limits, PickleError};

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

/// The callables and classes a pickle may name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Global {
    /// `numpy.core.multiarray._reconstruct` (also under `numpy._core`).
    Reconstruct,
    /// `numpy.core.numeric._frombuffer` (also under `numpy._core`).
    FromBuffer,
    /// `numpy.core.multiarray.scalar` (also under `numpy._core`).
    Scalar,
    /// `numpy.ndarray`.
    Ndarray,
    /// `numpy.dtype`.
    Dtype,
    /// `_codecs.encode`.
    CodecsEncode,
    Dict,
    List,
    Tuple,
    Set,
    FrozenSet,
    ByteArray,
    Bytes,
    /// `collections.OrderedDict`.
    OrderedDict,
}

impl Global {
    fn resolve(module: &str, name: &str) -> Option<Global> {
        let multiarray = matches!(module, "numpy.core.multiarray" | "numpy._core.multiarray");
        let numeric = matches!(module, "numpy.core.numeric" | "numpy._core.numeric");
        let builtins = matches!(module, "builtins" | "__builtin__");
        Some(match name {
            "_reconstruct" if multiarray => Global::Reconstruct,
            "scalar" if multiarray => Global::Scalar,
            "_frombuffer" if numeric => Global::FromBuffer,
            "ndarray" if module == "numpy" || multiarray => Global::Ndarray,
            "dtype" if module == "numpy" || multiarray => Global::Dtype,
            "encode" if module == "_codecs" => Global::CodecsEncode,
            "OrderedDict" if module == "collections" => Global::OrderedDict,
            "dict" if builtins => Global::Dict,
            "list" if builtins => Global::List,
            "tuple" if builtins => Global::Tuple,
            "set" if builtins => Global::Set,
            "frozenset" if builtins => Global::FrozenSet,
            "bytearray" if builtins => Global::ByteArray,
            "bytes" if builtins => Global::Bytes,
            _ => return None,
        })
    }

    fn name(self) -> &'static str {
        match self {
            Global::Reconstruct => "numpy.core.multiarray._reconstruct",
            Global::FromBuffer => "numpy.core.numeric._frombuffer",
            Global::Scalar => "numpy.core.multiarray.scalar",
            Global::Ndarray => "numpy.ndarray",
            Global::Dtype => "numpy.dtype",
            Global::CodecsEncode => "_codecs.encode",
            Global::Dict => "builtins.dict",
            Global::List => "builtins.list",
            Global::Tuple => "builtins.tuple",
            Global::Set => "builtins.set",
            Global::FrozenSet => "builtins.frozenset",
            Global::ByteArray => "builtins.bytearray",
            Global::Bytes => "builtins.bytes",
            Global::OrderedDict => "collections.OrderedDict",
        }
    }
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

/// The name of an opcode, for messages.
fn opname(op: u8) -> &'static str {
    match op {
        b'(' => "MARK",
        b'.' => "STOP",
        b'0' => "POP",
        b'1' => "POP_MARK",
        b'2' => "DUP",
        b'F' => "FLOAT",
        b'I' => "INT",
        b'J' => "BININT",
        b'K' => "BININT1",
        b'L' => "LONG",
        b'M' => "BININT2",
        b'N' => "NONE",
        b'P' => "PERSID",
        b'Q' => "BINPERSID",
        b'R' => "REDUCE",
        b'S' => "STRING",
        b'T' => "BINSTRING",
        b'U' => "SHORT_BINSTRING",
        b'V' => "UNICODE",
        b'X' => "BINUNICODE",
        b'a' => "APPEND",
        b'b' => "BUILD",
        b'c' => "GLOBAL",
        b'd' => "DICT",
        b'}' => "EMPTY_DICT",
        b'e' => "APPENDS",
        b'g' => "GET",
        b'h' => "BINGET",
        b'i' => "INST",
        b'j' => "LONG_BINGET",
        b'l' => "LIST",
        b']' => "EMPTY_LIST",
        b'o' => "OBJ",
        b'p' => "PUT",
        b'q' => "BINPUT",
        b'r' => "LONG_BINPUT",
        b's' => "SETITEM",
        b't' => "TUPLE",
        b')' => "EMPTY_TUPLE",
        b'u' => "SETITEMS",
        b'G' => "BINFLOAT",
        0x80 => "PROTO",
        0x81 => "NEWOBJ",
        0x82 => "EXT1",
        0x83 => "EXT2",
        0x84 => "EXT4",
        0x85 => "TUPLE1",
        0x86 => "TUPLE2",
        0x87 => "TUPLE3",
        0x88 => "NEWTRUE",
        0x89 => "NEWFALSE",
        0x8a => "LONG1",
        0x8b => "LONG4",
        b'B' => "BINBYTES",
        b'C' => "SHORT_BINBYTES",
        0x8c => "SHORT_BINUNICODE",
        0x8d => "BINUNICODE8",
        0x8e => "BINBYTES8",
        0x8f => "EMPTY_SET",
        0x90 => "ADDITEMS",
        0x91 => "FROZENSET",
        0x92 => "NEWOBJ_EX",
        0x93 => "STACK_GLOBAL",
        0x94 => "MEMOIZE",
        0x95 => "FRAME",
        0x96 => "BYTEARRAY8",
        0x97 => "NEXT_BUFFER",
        0x98 => "READONLY_BUFFER",
        _ => "unknown opcode",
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

    fn malformed(&self, message: impl Into<String>) -> PickleError {
        PickleError::Malformed {
            offset: self.at,
            opcode: opname(self.op),
            message: message.into(),
        }
    }

    fn refused(&self, what: impl Into<String>) -> PickleError {
        PickleError::Refused {
            offset: self.at,
            what: what.into(),
        }
    }

    fn text_error(&self, e: TextError) -> PickleError {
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

    fn decode_error(&self, e: DecodeError) -> PickleError {
        match e {
            DecodeError::Bad(m) => self.malformed(m),
            DecodeError::Budget(e) => e,
        }
    }

    // ----- reading the input -----

    fn remaining(&self) -> usize {
        self.input.len().saturating_sub(self.pos)
    }

    fn take(&mut self, n: usize, what: &str) -> R<&'a [u8]> {
        let rest = self.remaining();
        if n > rest {
            return Err(PickleError::Truncated {
                offset: self.input.len(),
                expected: if n == 1 {
                    what.to_string()
                } else {
                    format!(
                        "{what} ({n} bytes from byte {}, only {rest} left)",
                        self.pos
                    )
                },
            });
        }
        let s = self.input.get(self.pos..self.pos + n).unwrap_or_default();
        self.pos += n;
        Ok(s)
    }

    /// `n` bytes of a declared length: checked against what is left before anything else.
    fn take_declared(&mut self, n: u64, what: &str) -> R<&'a [u8]> {
        match usize::try_from(n) {
            Ok(n) => self.take(n, what),
            Err(_) => Err(PickleError::Truncated {
                offset: self.input.len(),
                expected: format!(
                    "{what} ({n} bytes from byte {}, only {} left)",
                    self.pos,
                    self.remaining()
                ),
            }),
        }
    }

    fn array<const N: usize>(&mut self, what: &str) -> R<[u8; N]> {
        let s = self.take(N, what)?;
        Ok(<[u8; N]>::try_from(s).unwrap_or([0; N]))
    }

    fn u8(&mut self, what: &str) -> R<u8> {
        Ok(self.array::<1>(what)?[0])
    }
    fn u16(&mut self, what: &str) -> R<u16> {
        Ok(u16::from_le_bytes(self.array(what)?))
    }
    fn u32(&mut self, what: &str) -> R<u32> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }
    fn i32(&mut self, what: &str) -> R<i32> {
        Ok(i32::from_le_bytes(self.array(what)?))
    }
    fn u64(&mut self, what: &str) -> R<u64> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }

    /// A protocol-0 argument: the bytes up to the next newline, which is consumed.
    fn line(&mut self, what: &str) -> R<&'a [u8]> {
        let rest = self.input.get(self.pos..).unwrap_or_default();
        match rest.iter().position(|&b| b == b'\n') {
            Some(i) => {
                let s = rest.get(..i).unwrap_or_default();
                self.pos += i + 1;
                Ok(s)
            }
            None => Err(PickleError::Truncated {
                offset: self.input.len(),
                expected: format!(
                    "a newline ending the {what} argument begun at byte {}",
                    self.pos
                ),
            }),
        }
    }

    /// A declared length of a 4-byte signed field (BINSTRING, LONG4).
    fn signed_len(&mut self, what: &str) -> R<u64> {
        let n = self.i32(what)?;
        u64::try_from(n).map_err(|_| self.malformed(format!("negative length {n}")))
    }

    // ----- the stack -----

    fn push(&mut self, it: Item) -> R<()> {
        reserve(&mut self.stack, 1, &mut self.budget, "the stack")?;
        self.stack.push(it);
        Ok(())
    }

    fn new_obj(&mut self, o: Obj<'a>, heap: usize) -> R<Item> {
        self.budget.charge(heap, "an object")?;
        reserve(&mut self.arena, 1, &mut self.budget, "the objects")?;
        self.arena.push(o);
        Ok(Item::Obj(self.arena.len() - 1))
    }

    fn push_obj(&mut self, o: Obj<'a>, heap: usize) -> R<()> {
        let it = self.new_obj(o, heap)?;
        self.push(it)
    }

    fn fence(&self) -> usize {
        self.marks.last().copied().unwrap_or(0)
    }

    fn underflow(&self) -> PickleError {
        self.malformed(if self.marks.is_empty() {
            "stack underflow: the stack is empty"
        } else {
            "stack underflow: nothing on the stack above the last MARK"
        })
    }

    fn pop(&mut self) -> R<Item> {
        if self.stack.len() <= self.fence() {
            return Err(self.underflow());
        }
        self.stack.pop().ok_or_else(|| self.underflow())
    }

    fn peek(&self) -> R<Item> {
        if self.stack.len() <= self.fence() {
            return Err(self.underflow());
        }
        self.stack.last().copied().ok_or_else(|| self.underflow())
    }

    /// Everything above the last MARK, which is removed.
    fn pop_mark(&mut self) -> R<Vec<Item>> {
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

    fn obj(&self, it: Item) -> Option<&Obj<'a>> {
        match it {
            Item::Obj(id) => self.arena.get(id),
            _ => None,
        }
    }

    fn type_name(&self, it: Item) -> &'static str {
        match it {
            Item::None => "None",
            Item::Bool(_) => "bool",
            Item::Int(_) => "int",
            Item::Float(_) => "float",
            Item::Obj(_) => self.obj(it).map_or("object", Obj::type_name),
        }
    }

    fn str_of(&self, it: Item) -> Option<&str> {
        match self.obj(it)? {
            Obj::Str(s) => Some(s),
            _ => None,
        }
    }

    /// The items of a list or tuple.
    fn seq_of(&self, it: Item) -> Option<&[Item]> {
        match self.obj(it)? {
            Obj::List(v) | Obj::Tuple(v) => Some(v),
            _ => None,
        }
    }

    /// Runs `f` on raw bytes for array data: bytes, bytearray, or a str of Latin-1
    /// characters (what `encoding='latin1'` makes of a Python 2 str; converting it is
    /// charged).
    fn with_raw<T>(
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
    fn args_of(&mut self, it: Item, what: &str) -> R<Vec<Item>> {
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

    fn int_of(&self, it: Item) -> Option<i64> {
        match it {
            Item::Int(i) => Some(i),
            Item::Bool(b) => Some(i64::from(b)),
            _ => None,
        }
    }

    // ----- the memo -----

    fn memo_get(&self, idx: u64) -> R<Item> {
        self.memo.get(&idx).copied().ok_or_else(|| {
            self.malformed(format!(
                "memo reference {idx} to nothing (the memo holds {} entries)",
                self.memo.len()
            ))
        })
    }

    fn memo_put(&mut self, idx: u64) -> R<()> {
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

    fn line_index(&mut self, what: &str) -> R<u64> {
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

    fn push_int(&mut self, i: Int) -> R<()> {
        match i {
            Int::Small(i) => self.push(Item::Int(i)),
            Int::Big(s) => {
                let n = s.len();
                self.push_obj(Obj::BigInt(s), n)
            }
        }
    }

    fn push_str_bytes(&mut self, b: &'a [u8]) -> R<()> {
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
    fn push_py2_str(&mut self, b: Cow<'a, [u8]>) -> R<()> {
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

    fn resolve(&self, module: &str, name: &str) -> R<Global> {
        Global::resolve(module, name).ok_or_else(|| PickleError::GlobalNotAllowed {
            offset: self.at,
            module: text::lossy(module.as_bytes()),
            name: text::lossy(name.as_bytes()),
        })
    }

    fn global_line(&mut self) -> R<Item> {
        let module = self.line("module name")?;
        let name = self.line("global name")?;
        let g = match (std::str::from_utf8(module), std::str::from_utf8(name)) {
            (Ok(module), Ok(name)) => self.resolve(module, name)?,
            _ => {
                return Err(PickleError::GlobalNotAllowed {
                    offset: self.at,
                    module: text::lossy(module),
                    name: text::lossy(name),
                })
            }
        };
        self.new_obj(Obj::Global(g), 0)
    }

    // ----- the loop -----

    fn execute(&mut self) -> R<Item> {
        loop {
            self.at = self.pos;
            self.budget.at = self.pos;
            self.op = 0;
            let op = self.u8("an opcode (the pickle has no STOP)")?;
            self.op = op;
            match op {
                b'.' => return self.pop(),
                b'(' => {
                    if self.marks.len() >= self.limits.max_depth {
                        return Err(PickleError::TooDeep {
                            offset: self.at,
                            limit: self.limits.max_depth,
                        });
                    }
                    reserve(&mut self.marks, 1, &mut self.budget, "the marks")?;
                    self.marks.push(self.stack.len());
                }
                b'0' => {
                    if self.stack.len() > self.fence() {
                        self.pop()?;
                    } else if self.marks.pop().is_none() {
                        return Err(self.underflow());
                    }
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let top = self.peek()?;
                    self.push(top)?;
                }
                // ----- numbers -----
                b'F' => {
                    let line = self.line("FLOAT")?;
                    let x = text::parse_float(line).map_err(|e| self.text_error(e))?;
                    self.push(Item::Float(x))?;
                }
                b'G' => {
                    let x = f64::from_be_bytes(self.array("the 8 bytes of BINFLOAT")?);
                    self.push(Item::Float(x))?;
                }
                b'I' => {
                    let line = self.line("INT")?;
                    match line {
                        b"00" => self.push(Item::Bool(false))?,
                        b"01" => self.push(Item::Bool(true))?,
                        _ => {
                            let i = text::parse_int(line).map_err(|e| self.text_error(e))?;
                            self.push_int(i)?;
                        }
                    }
                }
                b'L' => {
                    let line = self.line("LONG")?;
                    let line = line.strip_suffix(b"L").unwrap_or(line);
                    let i = text::parse_int(line).map_err(|e| self.text_error(e))?;
                    self.push_int(i)?;
                }
                b'J' => {
                    let i = self.i32("the 4 bytes of BININT")?;
                    self.push(Item::Int(i64::from(i)))?;
                }
                b'K' => {
                    let i = self.u8("the byte of BININT1")?;
                    self.push(Item::Int(i64::from(i)))?;
                }
                b'M' => {
                    let i = self.u16("the 2 bytes of BININT2")?;
                    self.push(Item::Int(i64::from(i)))?;
                }
                0x8a | 0x8b => {
                    let n = if op == 0x8a {
                        u64::from(self.u8("the 1-byte length of LONG1")?)
                    } else {
                        self.signed_len("the 4-byte length of LONG4")?
                    };
                    let b = self.take_declared(n, "the bytes of a long integer")?;
                    let i = text::long_from_bytes(b).map_err(|e| self.text_error(e))?;
                    self.push_int(i)?;
                }
                b'N' => self.push(Item::None)?,
                0x88 => self.push(Item::Bool(true))?,
                0x89 => self.push(Item::Bool(false))?,
                // ----- strings -----
                b'S' => {
                    let line = self.line("STRING")?;
                    self.budget.charge(line.len(), "a string")?;
                    let b = text::unquote_string(line).map_err(|e| self.text_error(e))?;
                    self.push_py2_str(Cow::Owned(b))?;
                }
                b'T' | b'U' => {
                    let n = if op == b'T' {
                        self.signed_len("the 4-byte length of BINSTRING")?
                    } else {
                        u64::from(self.u8("the 1-byte length of SHORT_BINSTRING")?)
                    };
                    let b = self.take_declared(n, "the data of a string")?;
                    self.push_py2_str(Cow::Borrowed(b))?;
                }
                b'V' => {
                    let line = self.line("UNICODE")?;
                    // Latin-1 characters take up to 2 bytes in UTF-8; the String grows once.
                    self.budget.charge(line.len().saturating_mul(3), "a str")?;
                    let s = text::raw_unicode_escape(line).map_err(|e| self.text_error(e))?;
                    self.push_obj(Obj::Str(Cow::Owned(s)), 0)?;
                }
                b'X' | 0x8c | 0x8d => {
                    let n = match op {
                        b'X' => u64::from(self.u32("the 4-byte length of BINUNICODE")?),
                        0x8c => u64::from(self.u8("the 1-byte length of SHORT_BINUNICODE")?),
                        _ => self.u64("the 8-byte length of BINUNICODE8")?,
                    };
                    let b = self.take_declared(n, "the data of a str")?;
                    self.push_str_bytes(b)?;
                }
                b'B' | b'C' | 0x8e | 0x96 => {
                    let n = match op {
                        b'B' => u64::from(self.u32("the 4-byte length of BINBYTES")?),
                        b'C' => u64::from(self.u8("the 1-byte length of SHORT_BINBYTES")?),
                        0x8e => self.u64("the 8-byte length of BINBYTES8")?,
                        _ => self.u64("the 8-byte length of BYTEARRAY8")?,
                    };
                    let b = self.take_declared(n, "the data of a bytes object")?;
                    self.push_obj(Obj::Bytes(Cow::Borrowed(b)), 0)?;
                }
                // ----- containers -----
                b']' => self.push_obj(Obj::List(Vec::new()), 0)?,
                b')' => self.push_obj(Obj::Tuple(Vec::new()), 0)?,
                b'}' => self.push_obj(Obj::Dict(Vec::new()), 0)?,
                0x8f => self.push_obj(Obj::Set(Vec::new()), 0)?,
                b'l' => {
                    let items = self.pop_mark()?;
                    self.push_obj(Obj::List(items), 0)?;
                }
                b't' => {
                    let items = self.pop_mark()?;
                    self.push_obj(Obj::Tuple(items), 0)?;
                }
                0x85..=0x87 => {
                    let n = usize::from(op - 0x84);
                    if self.stack.len() < self.fence() + n {
                        return Err(self.underflow());
                    }
                    self.budget.charge(n * size_of::<Item>(), "a tuple")?;
                    let items = self.stack.split_off(self.stack.len() - n);
                    self.push_obj(Obj::Tuple(items), 0)?;
                }
                0x91 => {
                    let items = self.pop_mark()?;
                    self.push_obj(Obj::FrozenSet(items), 0)?;
                }
                b'd' => {
                    let items = self.pop_mark()?;
                    let pairs = self.pairs(items)?;
                    self.push_obj(Obj::Dict(pairs), 0)?;
                }
                b'a' => {
                    let v = self.pop()?;
                    let target = self.peek()?;
                    self.extend_list(target, vec![v])?;
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    let target = self.peek()?;
                    self.extend_list(target, items)?;
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    let target = self.peek()?;
                    self.extend_dict(target, vec![(k, v)])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    let pairs = self.pairs(items)?;
                    let target = self.peek()?;
                    self.extend_dict(target, pairs)?;
                }
                0x90 => {
                    let items = self.pop_mark()?;
                    let target = self.peek()?;
                    let name = self.type_name(target);
                    match arena_mut(&mut self.arena, target) {
                        Some(Obj::Set(v)) => {
                            reserve(v, items.len(), &mut self.budget, "a set")?;
                            v.extend(items);
                        }
                        _ => return Err(self.malformed(format!("cannot ADDITEMS to a {name}"))),
                    }
                }
                // ----- the memo -----
                b'g' => {
                    let idx = self.line_index("GET")?;
                    let it = self.memo_get(idx)?;
                    self.push(it)?;
                }
                b'h' => {
                    let idx = self.u8("the 1-byte index of BINGET")?;
                    let it = self.memo_get(u64::from(idx))?;
                    self.push(it)?;
                }
                b'j' => {
                    let idx = self.u32("the 4-byte index of LONG_BINGET")?;
                    let it = self.memo_get(u64::from(idx))?;
                    self.push(it)?;
                }
                b'p' => {
                    let idx = self.line_index("PUT")?;
                    self.memo_put(idx)?;
                }
                b'q' => {
                    let idx = self.u8("the 1-byte index of BINPUT")?;
                    self.memo_put(u64::from(idx))?;
                }
                b'r' => {
                    let idx = self.u32("the 4-byte index of LONG_BINPUT")?;
                    self.memo_put(u64::from(idx))?;
                }
                0x94 => {
                    let idx = self.memo.len() as u64;
                    self.memo_put(idx)?;
                }
                // ----- globals and objects -----
                b'c' => {
                    let g = self.global_line()?;
                    self.push(g)?;
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Some(module), Some(name)) = (self.str_of(module), self.str_of(name))
                    else {
                        return Err(self.malformed("STACK_GLOBAL needs two str"));
                    };
                    let g = self.resolve(module, name)?;
                    let g = self.new_obj(Obj::Global(g), 0)?;
                    self.push(g)?;
                }
                b'R' | 0x81 => {
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    let args = self.args_of(args, "the arguments")?;
                    let r = self.call(callable, args)?;
                    self.push(r)?;
                }
                0x92 => {
                    let kwargs = self.pop()?;
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    if !matches!(self.obj(kwargs), Some(Obj::Dict(d)) if d.is_empty()) {
                        return Err(self.malformed("keyword arguments are not supported"));
                    }
                    let args = self.args_of(args, "the arguments")?;
                    let r = self.call(cls, args)?;
                    self.push(r)?;
                }
                b'i' => {
                    let g = self.global_line()?;
                    let args = self.pop_mark()?;
                    let r = self.call(g, args)?;
                    self.push(r)?;
                }
                b'o' => {
                    let mut args = self.pop_mark()?;
                    if args.is_empty() {
                        return Err(self.underflow());
                    }
                    let cls = args.remove(0);
                    let r = self.call(cls, args)?;
                    self.push(r)?;
                }
                b'b' => {
                    let state = self.pop()?;
                    let target = self.peek()?;
                    self.build(target, state)?;
                }
                // ----- framing and refusals -----
                0x80 => {
                    let p = self.u8("the protocol number of PROTO")?;
                    if p > HIGHEST_PROTOCOL {
                        return Err(self.refused(format!(
                            "pickle protocol {p} is newer than {HIGHEST_PROTOCOL}, the highest this reader knows"
                        )));
                    }
                }
                0x95 => {
                    let n = self.u64("the 8-byte length of FRAME")?;
                    if n > self.remaining() as u64 {
                        return Err(PickleError::Truncated {
                            offset: self.input.len(),
                            expected: format!(
                                "a frame of {n} bytes from byte {}, only {} left",
                                self.pos,
                                self.remaining()
                            ),
                        });
                    }
                }
                0x97 | 0x98 => {
                    return Err(self.refused(format!(
                        "out-of-band buffer ({}): the pickle was written with a buffer_callback \
                         and no buffers are supplied",
                        opname(op)
                    )))
                }
                b'P' | b'Q' => {
                    return Err(self.refused(format!(
                        "persistent id ({}): objects stored outside the pickle are not supported",
                        opname(op)
                    )))
                }
                0x82..=0x84 => {
                    let code = match op {
                        0x82 => u32::from(self.u8("the code of EXT1")?),
                        0x83 => u32::from(self.u16("the code of EXT2")?),
                        _ => self.u32("the code of EXT4")?,
                    };
                    return Err(self.refused(format!(
                        "extension code {code} ({}): the copyreg extension registry is not supported",
                        opname(op)
                    )));
                }
                _ => {
                    return Err(PickleError::UnknownOpcode {
                        offset: self.at,
                        byte: op,
                    })
                }
            }
        }
    }

    fn pairs(&self, items: Vec<Item>) -> R<Vec<(Item, Item)>> {
        if !items.len().is_multiple_of(2) {
            return Err(self.malformed(format!(
                "{} items above the MARK: keys and values must pair up",
                items.len()
            )));
        }
        let mut it = items.into_iter();
        let mut out = Vec::new();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            out.push((k, v));
        }
        Ok(out)
    }

    fn extend_list(&mut self, target: Item, items: Vec<Item>) -> R<()> {
        let name = self.type_name(target);
        let op = opname(self.op);
        let at = self.at;
        match arena_mut(&mut self.arena, target) {
            Some(Obj::List(v)) => {
                reserve(v, items.len(), &mut self.budget, "a list")?;
                v.extend(items);
                Ok(())
            }
            _ => Err(PickleError::Malformed {
                offset: at,
                opcode: op,
                message: format!("cannot append to a {name}"),
            }),
        }
    }

    fn extend_dict(&mut self, target: Item, pairs: Vec<(Item, Item)>) -> R<()> {
        let name = self.type_name(target);
        let op = opname(self.op);
        let at = self.at;
        match arena_mut(&mut self.arena, target) {
            Some(Obj::Dict(v)) => {
                reserve(v, pairs.len(), &mut self.budget, "a dict")?;
                v.extend(pairs);
                Ok(())
            }
            _ => Err(PickleError::Malformed {
                offset: at,
                opcode: op,
                message: format!("cannot set items of a {name}"),
            }),
        }
    }

    /// The items of an iterable argument of `list()`, `set()`, ...
    fn iterable(&self, it: Item) -> R<Vec<Item>> {
        match self.obj(it) {
            Some(Obj::List(v) | Obj::Tuple(v) | Obj::Set(v) | Obj::FrozenSet(v)) => Ok(v.clone()),
            Some(Obj::Dict(d)) => Ok(d.iter().map(|(k, _)| *k).collect()),
            _ => Err(self.malformed(format!("a {} is not iterable here", self.type_name(it)))),
        }
    }

    fn dtype_of(&self, it: Item) -> R<(super::value::DType, bool)> {
        let Some(Obj::Dtype(spec)) = self.obj(it) else {
            return Err(self.malformed(format!(
                "expected a numpy.dtype, found a {}",
                self.type_name(it)
            )));
        };
        numpy::resolve(spec).map_err(|e| match e {
            DtypeError::Object => self.refused(
                "object arrays (dtype 'O') are not supported: their elements would need \
                 executing pickled code",
            ),
            DtypeError::Unsupported(d) => PickleError::UnsupportedDtype {
                offset: self.at,
                dtype: d,
            },
        })
    }

    fn shape_of(&self, it: Item) -> R<Vec<usize>> {
        let bad = || {
            self.malformed(format!(
                "a shape must be a tuple of non-negative ints, found a {}",
                self.type_name(it)
            ))
        };
        if let Some(i) = self.int_of(it) {
            return usize::try_from(i).map(|d| vec![d]).map_err(|_| bad());
        }
        let items = self.seq_of(it).ok_or_else(bad)?;
        if items.len() > 64 {
            return Err(self.malformed(format!("{} dimensions (NumPy allows 64)", items.len())));
        }
        items
            .iter()
            .map(|&d| {
                self.int_of(d)
                    .and_then(|d| usize::try_from(d).ok())
                    .ok_or_else(bad)
            })
            .collect()
    }

    fn encode(&self, s: &str, encoding: Option<&str>) -> R<Vec<u8>> {
        let enc = encoding
            .unwrap_or("utf-8")
            .to_ascii_lowercase()
            .replace('_', "-");
        match enc.as_str() {
            "latin1" | "latin-1" | "iso-8859-1" | "iso8859-1" | "l1" => {
                latin1(s).ok_or_else(|| {
                    self.malformed("a character past U+00FF cannot be encoded as latin1")
                })
            }
            "utf-8" | "utf8" => Ok(s.as_bytes().to_vec()),
            "ascii" if s.is_ascii() => Ok(s.as_bytes().to_vec()),
            _ => Err(self.malformed(format!("encoding {enc:?} is not supported"))),
        }
    }

    /// `callable(*args)` for the allowed globals.
    fn call(&mut self, callable: Item, args: Vec<Item>) -> R<Item> {
        let g = match self.obj(callable) {
            Some(Obj::Global(g)) => *g,
            _ => {
                return Err(
                    self.malformed(format!("a {} is not callable", self.type_name(callable)))
                )
            }
        };
        let nargs = |lo: usize, hi: usize| -> R<()> {
            if args.len() < lo || args.len() > hi {
                Err(self.malformed(format!(
                    "{} takes {} arguments, got {}",
                    g.name(),
                    if lo == hi {
                        lo.to_string()
                    } else {
                        format!("{lo} to {hi}")
                    },
                    args.len()
                )))
            } else {
                Ok(())
            }
        };
        let arg = |i: usize| args.get(i).copied().unwrap_or(Item::None);
        match g {
            Global::Reconstruct => {
                nargs(3, 3)?;
                if !matches!(self.obj(arg(0)), Some(Obj::Global(Global::Ndarray))) {
                    return Err(self.malformed(format!(
                        "_reconstruct of a {}, not numpy.ndarray",
                        self.type_name(arg(0))
                    )));
                }
                self.new_obj(Obj::NewArray, 0)
            }
            Global::FromBuffer => {
                nargs(4, 4)?;
                let (dtype, big) = self.dtype_of(arg(1))?;
                let shape = self.shape_of(arg(2))?;
                let fortran = match self.str_of(arg(3)) {
                    Some("C" | "A") => false,
                    Some("F") => true,
                    _ => return Err(self.malformed("the order must be 'C' or 'F'")),
                };
                let array = self.with_raw(arg(0), "the buffer", |raw, budget| {
                    numpy::decode_array(dtype, big, shape, fortran, raw, budget)
                })?;
                self.new_obj(Obj::Array(Box::new(array)), 0)
            }
            Global::Scalar => {
                nargs(1, 2)?;
                let (dtype, big) = self.dtype_of(arg(0))?;
                let s = self.with_raw(arg(1), "the scalar's data", |raw, budget| {
                    numpy::decode_scalar(dtype, big, raw, budget)
                })?;
                match s {
                    Scalar::Bool(b) => Ok(Item::Bool(b)),
                    Scalar::Int(i) => Ok(Item::Int(i)),
                    Scalar::Float(x) => Ok(Item::Float(x)),
                    Scalar::BigUint(u) => {
                        let s = u.to_string();
                        let n = s.len();
                        self.new_obj(Obj::BigInt(s), n)
                    }
                    Scalar::Str(s) => {
                        let n = s.len();
                        self.new_obj(Obj::Str(Cow::Owned(s)), n)
                    }
                    Scalar::Bytes(b) => {
                        let n = b.len();
                        self.new_obj(Obj::Bytes(Cow::Owned(b)), n)
                    }
                }
            }
            Global::Dtype => {
                nargs(1, 3)?;
                let descr = self
                    .str_of(arg(0))
                    .ok_or_else(|| self.malformed("numpy.dtype needs a str"))?
                    .to_string();
                let n = descr.len();
                self.new_obj(
                    Obj::Dtype(Box::new(DtypeSpec {
                        descr,
                        byteorder: None,
                        elsize: None,
                        structured: false,
                    })),
                    n + size_of::<DtypeSpec>(),
                )
            }
            Global::Ndarray => Err(self.refused(
                "calling numpy.ndarray directly is not supported (only through _reconstruct)",
            )),
            Global::CodecsEncode => {
                nargs(1, 2)?;
                let s = self
                    .str_of(arg(0))
                    .ok_or_else(|| self.malformed("_codecs.encode needs a str"))?;
                let enc = if args.len() > 1 {
                    Some(
                        self.str_of(arg(1))
                            .ok_or_else(|| self.malformed("the encoding must be a str"))?,
                    )
                } else {
                    None
                };
                let b = self.encode(s, enc)?;
                let n = b.len();
                self.new_obj(Obj::Bytes(Cow::Owned(b)), n)
            }
            Global::Dict | Global::OrderedDict => {
                nargs(0, 1)?;
                let pairs = match args.first() {
                    None => Vec::new(),
                    Some(&a) => match self.obj(a) {
                        Some(Obj::Dict(d)) => d.clone(),
                        _ => {
                            let items = self.iterable(a)?;
                            items
                                .iter()
                                .map(|&p| match self.seq_of(p) {
                                    Some(&[k, v]) => Ok((k, v)),
                                    _ => Err(self.malformed("dict() needs pairs of key and value")),
                                })
                                .collect::<R<Vec<_>>>()?
                        }
                    },
                };
                let n = pairs.len() * size_of::<(Item, Item)>();
                self.new_obj(Obj::Dict(pairs), n)
            }
            Global::List | Global::Tuple | Global::Set | Global::FrozenSet => {
                nargs(0, 1)?;
                let items = match args.first() {
                    None => Vec::new(),
                    Some(&a) => self.iterable(a)?,
                };
                let n = items.len() * size_of::<Item>();
                let o = match g {
                    Global::List => Obj::List(items),
                    Global::Tuple => Obj::Tuple(items),
                    Global::Set => Obj::Set(items),
                    _ => Obj::FrozenSet(items),
                };
                self.new_obj(o, n)
            }
            Global::Bytes | Global::ByteArray => {
                nargs(0, 2)?;
                let b: Vec<u8> = match args.first() {
                    None => Vec::new(),
                    Some(&a) => match self.obj(a) {
                        Some(Obj::Bytes(b)) => b.to_vec(),
                        Some(Obj::Str(s)) => {
                            let enc =
                                match args.get(1) {
                                    Some(&e) => Some(self.str_of(e).ok_or_else(|| {
                                        self.malformed("the encoding must be a str")
                                    })?),
                                    None => None,
                                };
                            if enc.is_none() {
                                return Err(self.malformed("a str needs an encoding"));
                            }
                            self.encode(s, enc)?
                        }
                        Some(Obj::List(v) | Obj::Tuple(v)) => v
                            .iter()
                            .map(|&x| self.int_of(x).and_then(|x| u8::try_from(x).ok()))
                            .collect::<Option<Vec<u8>>>()
                            .ok_or_else(|| self.malformed("bytes must be in range(0, 256)"))?,
                        _ => {
                            return Err(self.malformed(format!(
                                "cannot make bytes of a {}",
                                self.type_name(a)
                            )))
                        }
                    },
                };
                let n = b.len();
                self.new_obj(Obj::Bytes(Cow::Owned(b)), n)
            }
        }
    }

    /// BUILD: `target.__setstate__(state)` for the objects that have a state.
    fn build(&mut self, target: Item, state: Item) -> R<()> {
        let id = match (target, self.obj(target)) {
            (Item::Obj(id), Some(Obj::NewArray | Obj::Dtype(_))) => id,
            _ => {
                return Err(self.malformed(format!(
                    "BUILD on a {} is not supported",
                    self.type_name(target)
                )))
            }
        };
        let st = self.args_of(state, "the state")?;
        if matches!(self.obj(target), Some(Obj::Dtype(_))) {
            // (version, byteorder, subarray, names, fields, elsize, alignment, flags[, metadata])
            let byteorder = st
                .get(1)
                .and_then(|&b| self.str_of(b))
                .and_then(|b| b.chars().next());
            let structured = st.iter().skip(2).take(3).any(|&x| x != Item::None);
            let elsize = if st.len() >= 7 {
                st.get(5).and_then(|&e| self.int_of(e))
            } else {
                None
            };
            if let Some(Obj::Dtype(spec)) = self.arena.get_mut(id) {
                if byteorder.is_some() {
                    spec.byteorder = byteorder;
                }
                spec.elsize = elsize;
                spec.structured = structured;
            }
            return Ok(());
        }
        // The ndarray state: ([version,] shape, dtype, is_fortran, data).
        let st = match st.len() {
            5 => st.get(1..).unwrap_or_default().to_vec(),
            4 => st,
            n => return Err(self.malformed(format!("an ndarray state has 4 or 5 items, not {n}"))),
        };
        let [shape, dtype, fortran, data] = <[Item; 4]>::try_from(st).unwrap_or([Item::None; 4]);
        let shape = self.shape_of(shape)?;
        let (dtype, big) = self.dtype_of(dtype)?;
        let fortran = self
            .int_of(fortran)
            .ok_or_else(|| self.malformed("is_fortran must be a bool"))?
            != 0;
        let array = self.with_raw(data, "the array data", |raw, budget| {
            numpy::decode_array(dtype, big, shape, fortran, raw, budget)
        })?;
        if let Some(slot) = self.arena.get_mut(id) {
            *slot = Obj::Array(Box::new(array));
        }
        Ok(())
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

/// Turns arena objects into the [`Value`] tree, charging every node to the budget (so a small
/// pickle that refers to one big object many times is refused, not expanded), refusing cycles
/// and nesting past the limit, and merging duplicate dict keys and set elements as Python does.
struct Builder<'m, 'a> {
    arena: &'m [Obj<'a>],
    budget: &'m mut Budget,
    at: usize,
    max_depth: usize,
    /// The containers being built: meeting one again is a cycle.
    open: HashSet<usize>,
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
    fn value(&mut self, root: Item) -> R<Value> {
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
