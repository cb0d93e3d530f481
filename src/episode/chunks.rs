//! HDF5 chunks decoded outside the library: the filter pipelines h5py writes for episode
//! files (gzip, shuffle, lzf, in any order, each possibly skipped per chunk), undone on the
//! calling thread, and the bytes turned into floats.
//!
//! The HDF5 library serialises every call behind one lock, its own inflate included. Reading
//! a chunk's stored bytes and decoding them here lets several threads decode at once, with a
//! faster inflater (libdeflate) than the zlib HDF5 links. Which pipelines qualify is decided
//! by [`Pipeline::of`]; anything else is read by HDF5 as before.
//!
//! Pure functions over byte slices: no file, no HDF5 call.

/// One filter of a pipeline this module can undo.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Filter {
    /// HDF5's deflate filter: a zlib stream (header, deflate data, Adler-32).
    Deflate,
    /// Byte shuffle of elements of the dataset's element size.
    Shuffle,
    /// LZF (h5py's filter 32000).
    Lzf,
}

/// A dataset's filter pipeline, in the order the filters were applied when writing: shuffles,
/// then at most one compressor, last (what h5py writes), so that every stage but the
/// compressor's holds exactly the chunk's bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pipeline(pub Vec<Filter>);

impl Pipeline {
    /// The pipeline of HDF5 filters, or `None` when one of them is not gzip, shuffle or lzf
    /// (fletcher32, szip, n-bit, scale-offset, blosc, user filters: HDF5 decodes those), or a
    /// compressor is followed by another filter.
    pub fn of(filters: &[hdf5::filters::Filter]) -> Option<Pipeline> {
        use hdf5::filters::Filter as F;
        let v = filters
            .iter()
            .map(|f| match f {
                F::Deflate(_) => Some(Filter::Deflate),
                F::Shuffle => Some(Filter::Shuffle),
                F::LZF => Some(Filter::Lzf),
                _ => None,
            })
            .collect::<Option<Vec<_>>>()?;
        let compressors = v.iter().filter(|f| **f != Filter::Shuffle).count();
        let last_compresses = v.last().is_some_and(|f| *f != Filter::Shuffle);
        (compressors == 0 || compressors == 1 && last_compresses).then_some(Pipeline(v))
    }
}

/// The element type of a dataset whose chunks are decoded here: IEEE little-endian floats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Elem {
    F16,
    F32,
    F64,
}

impl Elem {
    pub fn size(self) -> usize {
        match self {
            Elem::F16 => 2,
            Elem::F32 => 4,
            Elem::F64 => 8,
        }
    }
}

/// Why a chunk did not decode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DecodeError(pub String);

/// Reusable state of one decoding thread: the inflater and two scratch buffers.
pub struct Decoder {
    inflater: libdeflater::Decompressor,
    a: Vec<u8>,
    b: Vec<u8>,
}

impl Default for Decoder {
    fn default() -> Self {
        Decoder {
            inflater: libdeflater::Decompressor::new(),
            a: Vec::new(),
            b: Vec::new(),
        }
    }
}

impl std::fmt::Debug for Decoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Decoder")
    }
}

/// Floats decoded into: float16 kept as float16, f32 (from float16 or float32) or f64.
pub enum Out<'a> {
    F16(&'a mut [half::f16]),
    F32(&'a mut [f32]),
    F64(&'a mut [f64]),
}

impl Out<'_> {
    fn len(&self) -> usize {
        match self {
            Out::F16(o) => o.len(),
            Out::F32(o) => o.len(),
            Out::F64(o) => o.len(),
        }
    }
}

impl Decoder {
    /// Undoes `pipeline` on one stored chunk (`mask` bit `i` set: filter `i` was skipped for
    /// this chunk, as HDF5 does when an optional filter would not shrink it) and writes the
    /// chunk's first `out.len()` elements, of type `elem`, into `out`. The chunk must decode
    /// to exactly `chunk_elems` elements.
    pub fn decode(
        &mut self,
        stored: &[u8],
        pipeline: &Pipeline,
        mask: u32,
        elem: Elem,
        chunk_elems: usize,
        out: Out,
    ) -> Result<(), DecodeError> {
        let es = elem.size();
        let nbytes = chunk_elems
            .checked_mul(es)
            .ok_or_else(|| DecodeError("chunk too large".into()))?;
        if out.len() > chunk_elems {
            return Err(DecodeError(format!(
                "{} values asked of a chunk of {chunk_elems}",
                out.len()
            )));
        }
        let active: Vec<Filter> = pipeline
            .0
            .iter()
            .enumerate()
            .filter(|(i, _)| *i >= 32 || mask & (1 << i) == 0)
            .map(|(_, f)| *f)
            .collect();
        // The last filter to undo, if it is a shuffle, is fused with the conversion.
        let (rest, final_shuffle) = match active.split_first() {
            Some((Filter::Shuffle, rest)) if es > 1 => (rest, true),
            _ => (&active[..], false),
        };
        // Undo the other filters last-applied first, between the two scratch buffers.
        let (mut a, mut b) = (std::mem::take(&mut self.a), std::mem::take(&mut self.b));
        // Where the bytes are now: 0 the stored chunk, 1 `a`, 2 `b`.
        let mut at = 0;
        for f in rest.iter().rev() {
            let (src, dst): (&[u8], &mut Vec<u8>) = match at {
                0 => (stored, &mut a),
                1 => (&a, &mut b),
                _ => (&b, &mut a),
            };
            dst.resize(nbytes, 0);
            match f {
                Filter::Deflate => {
                    let n = self
                        .inflater
                        .zlib_decompress(src, dst)
                        .map_err(|e| DecodeError(format!("corrupt gzip data ({e})")))?;
                    if n != nbytes {
                        return Err(DecodeError(format!(
                            "gzip data decodes to {n} bytes, the chunk holds {nbytes}"
                        )));
                    }
                }
                Filter::Lzf => {
                    let n = lzf(src, dst)?;
                    if n != nbytes {
                        return Err(DecodeError(format!(
                            "lzf data decodes to {n} bytes, the chunk holds {nbytes}"
                        )));
                    }
                }
                Filter::Shuffle => {
                    if src.len() != nbytes {
                        return Err(DecodeError(format!(
                            "shuffled data of {} bytes, the chunk holds {nbytes}",
                            src.len()
                        )));
                    }
                    unshuffle(src, es, dst)
                }
            }
            at = if at == 1 { 2 } else { 1 };
        }
        let cur: &[u8] = match at {
            0 => stored,
            1 => &a,
            _ => &b,
        };
        if cur.len() != nbytes {
            return Err(DecodeError(format!(
                "the chunk holds {} bytes, {nbytes} expected",
                cur.len()
            )));
        }
        convert(cur, elem, final_shuffle, chunk_elems, out);
        (self.a, self.b) = (a, b);
        Ok(())
    }
}

/// LZF-decompresses `src` into `dst` (its whole length available); the size written.
fn lzf(src: &[u8], dst: &mut [u8]) -> Result<usize, DecodeError> {
    if src.is_empty() {
        return Err(DecodeError("empty lzf chunk".into()));
    }
    let (Ok(in_len), Ok(out_len)) = (u32::try_from(src.len()), u32::try_from(dst.len())) else {
        return Err(DecodeError("lzf chunk too large".into()));
    };
    // SAFETY: lzf_decompress reads at most `in_len` bytes from `src` and writes at most
    // `out_len` bytes to `dst`, both the lengths of live slices (liblzf's documented
    // contract); it returns the bytes written, or 0 on corrupt input or too small an output.
    let n = unsafe {
        lzf_sys::lzf_decompress(
            src.as_ptr().cast(),
            in_len,
            dst.as_mut_ptr().cast(),
            out_len,
        )
    };
    if n == 0 {
        return Err(DecodeError("corrupt lzf data".into()));
    }
    Ok(n as usize)
}

/// HDF5's shuffle undone: byte `b` of element `i` is `src[b * count + i]`; bytes past the
/// last whole element are copied as they are.
fn unshuffle(src: &[u8], es: usize, dst: &mut [u8]) {
    let n = src.len().min(dst.len());
    let count = n / es;
    for b in 0..es {
        let plane = &src[b * count..(b + 1) * count];
        for (i, &x) in plane.iter().enumerate() {
            dst[i * es + b] = x;
        }
    }
    dst[count * es..n].copy_from_slice(&src[count * es..n]);
}

/// Little-endian bytes (shuffled when `shuffled`) to floats, the first `out.len()` elements.
fn convert(src: &[u8], elem: Elem, shuffled: bool, elems: usize, out: Out) {
    match (elem, out) {
        (Elem::F32, Out::F32(o)) => {
            if shuffled {
                let (p0, rest) = src.split_at(elems);
                let (p1, rest) = rest.split_at(elems);
                let (p2, p3) = rest.split_at(elems);
                let n = o.len();
                let (p0, p1, p2, p3) = (&p0[..n], &p1[..n], &p2[..n], &p3[..n]);
                for i in 0..n {
                    o[i] = f32::from_le_bytes([p0[i], p1[i], p2[i], p3[i]]);
                }
            } else {
                for (x, b) in o.iter_mut().zip(src.chunks_exact(4)) {
                    *x = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                }
            }
        }
        (Elem::F16, Out::F16(o)) => {
            if shuffled {
                let (p0, p1) = src.split_at(elems);
                for (i, x) in o.iter_mut().enumerate() {
                    *x = half::f16::from_le_bytes([p0[i], p1[i]]);
                }
            } else {
                for (x, b) in o.iter_mut().zip(src.chunks_exact(2)) {
                    *x = half::f16::from_le_bytes([b[0], b[1]]);
                }
            }
        }
        (Elem::F16, Out::F32(o)) => {
            if shuffled {
                let (p0, p1) = src.split_at(elems);
                for (i, x) in o.iter_mut().enumerate() {
                    *x = half::f16::from_le_bytes([p0[i], p1[i]]).to_f32();
                }
            } else {
                for (x, b) in o.iter_mut().zip(src.chunks_exact(2)) {
                    *x = half::f16::from_le_bytes([b[0], b[1]]).to_f32();
                }
            }
        }
        (Elem::F64, Out::F64(o)) => {
            if shuffled {
                let p: Vec<&[u8]> = src.chunks_exact(elems).take(8).collect();
                for (i, x) in o.iter_mut().enumerate() {
                    *x = f64::from_le_bytes([
                        p[0][i], p[1][i], p[2][i], p[3][i], p[4][i], p[5][i], p[6][i], p[7][i],
                    ]);
                }
            } else {
                for (x, b) in o.iter_mut().zip(src.chunks_exact(8)) {
                    let mut a = [0u8; 8];
                    a.copy_from_slice(b);
                    *x = f64::from_le_bytes(a);
                }
            }
        }
        // The caller picks the output type from the element type; a mismatch is a bug.
        (e, _) => unreachable!("element type {e:?} into the wrong output type"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shuffle(src: &[u8], es: usize) -> Vec<u8> {
        let count = src.len() / es;
        let mut out = vec![0u8; src.len()];
        for i in 0..count {
            for b in 0..es {
                out[b * count + i] = src[i * es + b];
            }
        }
        out[count * es..].copy_from_slice(&src[count * es..]);
        out
    }

    fn zlib(src: &[u8]) -> Vec<u8> {
        let mut c = libdeflater::Compressor::new(libdeflater::CompressionLvl::new(4).unwrap());
        let mut out = vec![0u8; c.zlib_compress_bound(src.len())];
        let n = c.zlib_compress(src, &mut out).unwrap();
        out.truncate(n);
        out
    }

    fn lzf_compress(src: &[u8]) -> Vec<u8> {
        let mut out = vec![0u8; src.len() * 2 + 16];
        // SAFETY: both lengths are those of live slices.
        let n = unsafe {
            lzf_sys::lzf_compress(
                src.as_ptr().cast(),
                src.len() as u32,
                out.as_mut_ptr().cast(),
                out.len() as u32,
            )
        };
        assert!(n > 0);
        out.truncate(n as usize);
        out
    }

    fn values(n: usize) -> Vec<f32> {
        (0..n).map(|i| (i as f32 * 0.37).sin() / 7.0).collect()
    }

    #[test]
    fn every_pipeline_and_mask_decodes_to_the_values() {
        let v = values(1000);
        let raw: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        let mut d = Decoder::default();
        use Filter::*;
        for pipe in [
            vec![],
            vec![Deflate],
            vec![Shuffle],
            vec![Shuffle, Deflate],
            vec![Lzf],
            vec![Shuffle, Lzf],
            vec![Shuffle, Shuffle, Deflate],
        ] {
            for mask in 0..(1u32 << pipe.len()) {
                let mut stored = raw.clone();
                for (i, f) in pipe.iter().enumerate() {
                    if mask & (1 << i) != 0 {
                        continue;
                    }
                    stored = match f {
                        Deflate => zlib(&stored),
                        Shuffle => shuffle(&stored, 4),
                        Lzf => lzf_compress(&stored),
                    };
                }
                let mut out = vec![0f32; 1000];
                d.decode(
                    &stored,
                    &Pipeline(pipe.clone()),
                    mask,
                    Elem::F32,
                    1000,
                    Out::F32(&mut out),
                )
                .unwrap();
                assert_eq!(out, v, "{pipe:?} mask {mask}");
                // A prefix only.
                let mut part = vec![0f32; 10];
                d.decode(
                    &stored,
                    &Pipeline(pipe.clone()),
                    mask,
                    Elem::F32,
                    1000,
                    Out::F32(&mut part),
                )
                .unwrap();
                assert_eq!(part, v[..10]);
            }
        }
    }

    #[test]
    fn only_shuffles_then_one_compressor_are_decoded_here() {
        use hdf5::filters::Filter as F;
        let ok = |f: &[F]| Pipeline::of(f).is_some();
        assert!(ok(&[]));
        assert!(ok(&[F::Shuffle, F::Deflate(4)]));
        assert!(ok(&[F::LZF]));
        assert!(ok(&[F::Shuffle]));
        assert!(!ok(&[F::Deflate(4), F::Shuffle]));
        assert!(!ok(&[F::Deflate(4), F::LZF]));
        assert!(!ok(&[F::Shuffle, F::Fletcher32]));
        assert!(!ok(&[F::Fletcher32, F::Deflate(4)]));
    }

    #[test]
    fn float16_and_float64_convert_exactly() {
        let v = values(300);
        let h: Vec<half::f16> = v.iter().map(|&x| half::f16::from_f32(x)).collect();
        let raw: Vec<u8> = h.iter().flat_map(|x| x.to_le_bytes()).collect();
        let mut d = Decoder::default();
        for pipe in [vec![], vec![Filter::Shuffle, Filter::Deflate]] {
            let stored = if pipe.is_empty() {
                raw.clone()
            } else {
                zlib(&shuffle(&raw, 2))
            };
            let mut out = vec![0f32; 300];
            d.decode(
                &stored,
                &Pipeline(pipe.clone()),
                0,
                Elem::F16,
                300,
                Out::F32(&mut out),
            )
            .unwrap();
            let want: Vec<f32> = h.iter().map(|x| x.to_f32()).collect();
            assert_eq!(out, want);
            // Kept as float16.
            let mut kept = vec![half::f16::ZERO; 300];
            d.decode(
                &stored,
                &Pipeline(pipe),
                0,
                Elem::F16,
                300,
                Out::F16(&mut kept),
            )
            .unwrap();
            assert_eq!(kept, h);
        }
        let w: Vec<f64> = v.iter().map(|&x| x as f64 * 1.000001).collect();
        let raw: Vec<u8> = w.iter().flat_map(|x| x.to_le_bytes()).collect();
        let stored = zlib(&shuffle(&raw, 8));
        let mut out = vec![0f64; 300];
        d.decode(
            &stored,
            &Pipeline(vec![Filter::Shuffle, Filter::Deflate]),
            0,
            Elem::F64,
            300,
            Out::F64(&mut out),
        )
        .unwrap();
        assert_eq!(out, w);
    }

    #[test]
    fn corrupt_or_short_chunks_are_errors() {
        let v = values(256);
        let raw: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        let mut d = Decoder::default();
        let mut out = vec![0f32; 256];
        let z = zlib(&raw);
        // A flipped byte in the deflate data or the checksum.
        for pos in [z.len() / 2, z.len() - 1] {
            let mut bad = z.clone();
            bad[pos] ^= 0x55;
            let e = d
                .decode(
                    &bad,
                    &Pipeline(vec![Filter::Deflate]),
                    0,
                    Elem::F32,
                    256,
                    Out::F32(&mut out),
                )
                .unwrap_err();
            assert!(e.0.contains("gzip"), "{e:?}");
        }
        // Cut short.
        let e = d
            .decode(
                &z[..z.len() / 3],
                &Pipeline(vec![Filter::Deflate]),
                0,
                Elem::F32,
                256,
                Out::F32(&mut out),
            )
            .unwrap_err();
        assert!(e.0.contains("gzip"), "{e:?}");
        // Data that decodes to more or fewer bytes than the chunk holds.
        let e = d
            .decode(
                &z,
                &Pipeline(vec![Filter::Deflate]),
                0,
                Elem::F32,
                200,
                Out::F32(&mut out[..200]),
            )
            .unwrap_err();
        assert!(e.0.contains("gzip"), "{e:?}");
        let e = d
            .decode(
                &z,
                &Pipeline(vec![Filter::Deflate]),
                0,
                Elem::F32,
                300,
                Out::F32(&mut out),
            )
            .unwrap_err();
        assert!(e.0.contains("decodes to 1024 bytes"), "{e:?}");
        // Raw bytes of the wrong length, lzf garbage, an empty chunk.
        let e = d
            .decode(
                &raw[..1000],
                &Pipeline(vec![]),
                0,
                Elem::F32,
                256,
                Out::F32(&mut out),
            )
            .unwrap_err();
        assert!(e.0.contains("1000 bytes"), "{e:?}");
        for stored in [&[0xffu8; 40][..], &[][..]] {
            let e = d
                .decode(
                    stored,
                    &Pipeline(vec![Filter::Lzf]),
                    0,
                    Elem::F32,
                    256,
                    Out::F32(&mut out),
                )
                .unwrap_err();
            assert!(e.0.contains("lzf"), "{e:?}");
        }
    }
}
