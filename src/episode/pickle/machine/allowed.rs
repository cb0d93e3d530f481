//! The security boundary: everything a pickle may name and have rebuilt. A pickle names
//! callables and classes by module and name (GLOBAL, STACK_GLOBAL); only those of [`Global`]
//! are found, anything else is refused with its name (`PickleError::GlobalNotAllowed`), and
//! calling one (REDUCE, NEWOBJ, INST, OBJ) or setting its state (BUILD) does only what
//! [`Machine::call`] and [`Machine::build`] below say: NumPy arrays, scalars and dtypes
//! decoded from bytes, the builtin containers, bytes from str. Nothing is executed, imported or
//! looked up by name anywhere else: to review what a pickle can make, read this file (and, in
//! `opcodes`, the opcodes that would reach outside the pickle, which are refused: persistent
//! ids, the extension registry, out-of-band buffers).

use std::borrow::Cow;
use std::mem::size_of;

use super::super::numpy::{self, DtypeError, DtypeSpec, Scalar};
use super::super::text;
use super::super::PickleError;
use super::{latin1, Item, Machine, Obj, R};

/// The callables and classes a pickle may name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Global {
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
    pub(super) fn resolve(module: &str, name: &str) -> Option<Global> {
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

    pub(super) fn name(self) -> &'static str {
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

impl<'a> Machine<'a> {
    pub(super) fn resolve(&self, module: &str, name: &str) -> R<Global> {
        Global::resolve(module, name).ok_or_else(|| PickleError::GlobalNotAllowed {
            offset: self.at,
            module: text::lossy(module.as_bytes()),
            name: text::lossy(name.as_bytes()),
        })
    }

    pub(super) fn global_line(&mut self) -> R<Item> {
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

    /// The items of an iterable argument of `list()`, `set()`, ...
    pub(super) fn iterable(&self, it: Item) -> R<Vec<Item>> {
        match self.obj(it) {
            Some(Obj::List(v) | Obj::Tuple(v) | Obj::Set(v) | Obj::FrozenSet(v)) => Ok(v.clone()),
            Some(Obj::Dict(d)) => Ok(d.iter().map(|(k, _)| *k).collect()),
            _ => Err(self.malformed(format!("a {} is not iterable here", self.type_name(it)))),
        }
    }

    pub(super) fn dtype_of(&self, it: Item) -> R<(super::super::value::DType, bool)> {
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

    pub(super) fn shape_of(&self, it: Item) -> R<Vec<usize>> {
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

    pub(super) fn encode(&self, s: &str, encoding: Option<&str>) -> R<Vec<u8>> {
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
    pub(super) fn call(&mut self, callable: Item, args: Vec<Item>) -> R<Item> {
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
    pub(super) fn build(&mut self, target: Item, state: Item) -> R<()> {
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
