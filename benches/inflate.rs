//! Inflaters compared on the stored chunks of an episode file: libdeflate (the `libdeflater`
//! crate, what attnscope's reader uses), zlib-rs, and zlib (the C library HDF5 and h5py use,
//! through libz-sys), each inflating every chunk into a buffer of the chunk's size, best of
//! several passes. Chunks come from benches/dump_chunks.py.
//!
//!     cargo bench --bench inflate -- CHUNKS.bin RAW_CHUNK_BYTES [PASSES]

use std::time::Instant;

fn chunks(path: &str) -> Vec<Vec<u8>> {
    let b = std::fs::read(path).expect("read the chunk file");
    let mut out = Vec::new();
    let mut i = 0;
    while i + 4 <= b.len() {
        let n = u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]) as usize;
        out.push(b[i + 4..i + 4 + n].to_vec());
        i += 4 + n;
    }
    out
}

fn best(passes: usize, mut f: impl FnMut() -> usize) -> (f64, usize) {
    let mut t = f64::INFINITY;
    let mut bytes = 0;
    for _ in 0..passes {
        let t0 = Instant::now();
        bytes = f();
        t = t.min(t0.elapsed().as_secs_f64());
    }
    (t, bytes)
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    if args.len() < 2 {
        eprintln!("usage: inflate CHUNKS.bin RAW_CHUNK_BYTES [PASSES]");
        return;
    }
    let cs = chunks(&args[0]);
    let raw: usize = args[1].parse().expect("RAW_CHUNK_BYTES");
    let passes: usize = args.get(2).and_then(|p| p.parse().ok()).unwrap_or(5);
    let stored: usize = cs.iter().map(|c| c.len()).sum();
    let mut out = vec![0u8; raw];

    let mut d = libdeflater::Decompressor::new();
    let lib = best(passes, || {
        cs.iter()
            .map(|c| d.zlib_decompress(c, &mut out).expect("libdeflate"))
            .sum()
    });
    let rs = best(passes, || {
        cs.iter()
            .map(|c| {
                let (o, rc) = zlib_rs::decompress_slice(&mut out, c, Default::default());
                assert_eq!(rc, zlib_rs::ReturnCode::Ok);
                o.len()
            })
            .sum()
    });
    let z = best(passes, || {
        cs.iter()
            .map(|c| {
                let mut n = out.len() as libz_sys::uLongf;
                // SAFETY: `out` has `n` writable bytes and `c` is a live slice of its length:
                // zlib's documented uncompress contract.
                let rc = unsafe {
                    libz_sys::uncompress(
                        out.as_mut_ptr(),
                        &mut n,
                        c.as_ptr(),
                        c.len() as libz_sys::uLong,
                    )
                };
                assert_eq!(rc, libz_sys::Z_OK);
                n as usize
            })
            .sum()
    });
    println!(
        "{} chunks, {:.1} MB stored -> {:.1} MB ({:.0}% of raw); best of {passes}:",
        cs.len(),
        stored as f64 / 1e6,
        lib.1 as f64 / 1e6,
        100.0 * stored as f64 / lib.1 as f64
    );
    for (name, (t, n)) in [("libdeflate", lib), ("zlib-rs", rs), ("zlib", z)] {
        println!(
            "  {name:<11} {:8.2} ms  {:7.0} MB/s out  {:.2}x zlib",
            t * 1e3,
            n as f64 / t / 1e6,
            z.0 / t
        );
    }
}
