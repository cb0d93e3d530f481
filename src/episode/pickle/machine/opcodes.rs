//! The loop: every opcode of protocols 0 to 5, and the helpers of the container opcodes.

use std::borrow::Cow;

use super::super::text;
use super::super::PickleError;
use super::{arena_mut, reserve, Item, Machine, Obj, HIGHEST_PROTOCOL, R};

/// The name of an opcode, for messages.
pub(super) fn opname(op: u8) -> &'static str {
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

impl<'a> Machine<'a> {
    pub(super) fn execute(&mut self) -> R<Item> {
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

    pub(super) fn pairs(&self, items: Vec<Item>) -> R<Vec<(Item, Item)>> {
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

    pub(super) fn extend_list(&mut self, target: Item, items: Vec<Item>) -> R<()> {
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

    pub(super) fn extend_dict(&mut self, target: Item, pairs: Vec<(Item, Item)>) -> R<()> {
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
}
