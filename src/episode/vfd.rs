//! A read-only HDF5 file driver for the files HDF5 refuses as they are (FORMAT.md, "Recordings
//! that stopped"): one a writer has open, or had when it died, or one cut short. It reads as
//! HDF5's own POSIX driver (`sec2`) does, with one difference: the bytes a read asks for past
//! the end of the file come back as 0xFF, not as zeros.
//!
//! Why: in such a file HDF5's addresses may point past the end (the superblock says the file is
//! longer than it is, or a writer had allocated space it never wrote). A checksummed structure
//! read there fails its checksum either way, but a global heap collection (where variable-length
//! strings live, without a checksum) cut by the end of the file, its tail read as zeros, sends
//! HDF5's parser round for ever (an object of index 0 and size 0 does not advance it:
//! H5HGcache.c); read as 0xFF, its sizes run off the buffer and HDF5 says so. Everything else
//! (locks, SWMR, the feature flags) is sec2's.

use std::ffi::{c_char, c_int, c_uint, c_ulong, c_void};
use std::os::unix::fs::{FileExt, MetadataExt};
use std::os::unix::io::AsRawFd;
use std::sync::OnceLock;

use hdf5_sys::h5::{haddr_t, herr_t, hsize_t};
use hdf5_sys::h5f::H5F_close_degree_t;
use hdf5_sys::h5i::hid_t;

/// HDF5's `H5FD_t` (H5FDdevelop.h, HDF5 2.x): the public part of an open file, first in a
/// driver's own struct; HDF5 fills it in after `open`.
#[repr(C)]
struct FdPublic {
    driver_id: hid_t,
    cls: *const Class,
    fileno: c_ulong,
    access_flags: c_uint,
    feature_flags: c_ulong,
    maxaddr: haddr_t,
    base_addr: haddr_t,
    threshold: hsize_t,
    alignment: hsize_t,
    paged_aggr: bool,
}

type Unused = Option<unsafe extern "C" fn()>;

/// `H5FD_mem_t`, as the C enum's int (any value HDF5 passes is then a valid Rust value).
type MemType = c_int;
const H5FD_MEM_SUPER: MemType = 1;
const H5FD_MEM_DRAW: MemType = 3;

/// HDF5's `H5FD_class_t` (H5FDdevelop.h, HDF5 2.x, version 1), field for field.
#[repr(C)]
struct Class {
    version: c_uint,
    value: c_int,
    name: *const c_char,
    maxaddr: haddr_t,
    fc_degree: H5F_close_degree_t,
    terminate: Unused,
    sb_size: Unused,
    sb_encode: Unused,
    sb_decode: Unused,
    fapl_size: usize,
    fapl_get: Unused,
    fapl_copy: Unused,
    fapl_free: Unused,
    dxpl_size: usize,
    dxpl_copy: Unused,
    dxpl_free: Unused,
    open: Option<unsafe extern "C" fn(*const c_char, c_uint, hid_t, haddr_t) -> *mut FdPublic>,
    close: Option<unsafe extern "C" fn(*mut FdPublic) -> herr_t>,
    cmp: Option<unsafe extern "C" fn(*const FdPublic, *const FdPublic) -> c_int>,
    query: Option<unsafe extern "C" fn(*const FdPublic, *mut c_ulong) -> herr_t>,
    get_type_map: Unused,
    alloc: Unused,
    free: Unused,
    get_eoa: Option<unsafe extern "C" fn(*const FdPublic, MemType) -> haddr_t>,
    set_eoa: Option<unsafe extern "C" fn(*mut FdPublic, MemType, haddr_t) -> herr_t>,
    get_eof: Option<unsafe extern "C" fn(*const FdPublic, MemType) -> haddr_t>,
    get_handle: Option<unsafe extern "C" fn(*mut FdPublic, hid_t, *mut *mut c_void) -> herr_t>,
    read: Option<
        unsafe extern "C" fn(*mut FdPublic, MemType, hid_t, haddr_t, usize, *mut c_void) -> herr_t,
    >,
    write: Option<
        unsafe extern "C" fn(
            *mut FdPublic,
            MemType,
            hid_t,
            haddr_t,
            usize,
            *const c_void,
        ) -> herr_t,
    >,
    read_vector: Unused,
    write_vector: Unused,
    read_selection: Unused,
    write_selection: Unused,
    flush: Unused,
    truncate: Option<unsafe extern "C" fn(*mut FdPublic, hid_t, bool) -> herr_t>,
    lock: Option<unsafe extern "C" fn(*mut FdPublic, bool) -> herr_t>,
    unlock: Option<unsafe extern "C" fn(*mut FdPublic) -> herr_t>,
    del: Unused,
    ctl: Option<
        unsafe extern "C" fn(*mut FdPublic, u64, u64, *const c_void, *mut *mut c_void) -> herr_t,
    >,
    fl_map: [MemType; 7],
}

// SAFETY: the class is immutable after construction and only read by HDF5; its pointers are to
// 'static data and functions.
unsafe impl Sync for Class {}
unsafe impl Send for Class {}

/// One open file: HDF5's public part first (HDF5 casts between the two).
#[repr(C)]
struct Fd {
    public: FdPublic,
    file: std::fs::File,
    /// The descriptor, where `get_handle` points.
    raw: c_int,
    eoa: haddr_t,
    dev: u64,
    ino: u64,
}

/// What past-the-end bytes read as.
const FILL: u8 = 0xFF;

const H5FD_CLASS_VERSION: c_uint = 1;
/// A driver value in the range HDF5 leaves to drivers being tried out (256-511).
const VALUE: c_int = 0x1f5;
const MAXADDR: haddr_t = (1 << 63) - 1;
const H5F_ACC_RDWR: c_uint = 0x0001;
const H5F_ACC_TRUNC: c_uint = 0x0002;
const H5F_ACC_CREAT: c_uint = 0x0010;
const H5FD_CTL_FAIL_IF_UNKNOWN_FLAG: u64 = 0x0001;
/// sec2's feature flags: aggregate and accumulate metadata, sieve data, aggregate small data,
/// a POSIX handle, SWMR, compatible with the default driver.
const FEATURES: c_ulong = 0x0001 | 0x0006 | 0x0008 | 0x0010 | 0x0080 | 0x1000 | 0x8000;

static CLASS: Class = Class {
    version: H5FD_CLASS_VERSION,
    value: VALUE,
    name: c"attnscope-past-the-end".as_ptr(),
    maxaddr: MAXADDR,
    fc_degree: H5F_close_degree_t::H5F_CLOSE_WEAK,
    terminate: None,
    sb_size: None,
    sb_encode: None,
    sb_decode: None,
    fapl_size: 0,
    fapl_get: None,
    fapl_copy: None,
    fapl_free: None,
    dxpl_size: 0,
    dxpl_copy: None,
    dxpl_free: None,
    open: Some(open),
    close: Some(close),
    cmp: Some(cmp),
    query: Some(query),
    get_type_map: None,
    alloc: None,
    free: None,
    get_eoa: Some(get_eoa),
    set_eoa: Some(set_eoa),
    get_eof: Some(get_eof),
    get_handle: Some(get_handle),
    read: Some(read),
    write: Some(write),
    read_vector: None,
    write_vector: None,
    read_selection: None,
    write_selection: None,
    flush: None,
    truncate: Some(truncate),
    lock: Some(lock),
    unlock: Some(unlock),
    del: None,
    ctl: Some(ctl),
    // H5FD_FLMAP_DICHOTOMY: raw data and global heap on one free list, all else on the other.
    fl_map: [
        H5FD_MEM_SUPER,
        H5FD_MEM_SUPER,
        H5FD_MEM_SUPER,
        H5FD_MEM_DRAW,
        H5FD_MEM_DRAW,
        H5FD_MEM_SUPER,
        H5FD_MEM_SUPER,
    ],
};

/// The driver's identifier, registered at first use (under HDF5's lock).
pub fn driver() -> Option<hid_t> {
    static ID: OnceLock<Option<hid_t>> = OnceLock::new();
    *ID.get_or_init(|| {
        let _guard = hdf5_sys::LOCK.lock();
        // SAFETY: CLASS is a 'static H5FD_class_t of HDF5 2.x's layout (version 1); HDF5 copies
        // it and calls its functions with the pointers they expect.
        let id = unsafe { hdf5_sys::h5fd::H5FDregister((&raw const CLASS).cast()) };
        (id >= 0).then_some(id)
    })
}

unsafe extern "C" fn open(
    name: *const c_char,
    flags: c_uint,
    _fapl: hid_t,
    _maxaddr: haddr_t,
) -> *mut FdPublic {
    if name.is_null() || flags & (H5F_ACC_RDWR | H5F_ACC_TRUNC | H5F_ACC_CREAT) != 0 {
        return std::ptr::null_mut(); // read-only
    }
    // SAFETY: HDF5 passes a NUL-terminated file name.
    let name = unsafe { std::ffi::CStr::from_ptr(name) };
    use std::os::unix::ffi::OsStrExt;
    let path = std::path::Path::new(std::ffi::OsStr::from_bytes(name.to_bytes()));
    let Ok(file) = std::fs::File::open(path) else {
        return std::ptr::null_mut();
    };
    let Ok(meta) = file.metadata() else {
        return std::ptr::null_mut();
    };
    let fd = Box::new(Fd {
        // SAFETY: all zeros is a valid FdPublic (integers, a null pointer, false); HDF5 fills it.
        public: unsafe { std::mem::zeroed() },
        raw: file.as_raw_fd(),
        file,
        eoa: 0,
        dev: meta.dev(),
        ino: meta.ino(),
    });
    Box::into_raw(fd).cast()
}

/// The driver's struct behind HDF5's pointer.
///
/// # Safety
/// `f` is a pointer `open` returned and `close` has not freed.
unsafe fn fd<'a>(f: *const FdPublic) -> &'a Fd {
    // SAFETY: as the function says; Fd starts with FdPublic (repr(C)).
    unsafe { &*f.cast::<Fd>() }
}

unsafe extern "C" fn close(f: *mut FdPublic) -> herr_t {
    if !f.is_null() {
        // SAFETY: `f` came from Box::into_raw in `open`; HDF5 closes it once.
        drop(unsafe { Box::from_raw(f.cast::<Fd>()) });
    }
    0
}

unsafe extern "C" fn cmp(a: *const FdPublic, b: *const FdPublic) -> c_int {
    // SAFETY: both are open files of this driver.
    let (a, b) = unsafe { (fd(a), fd(b)) };
    match (a.dev, a.ino).cmp(&(b.dev, b.ino)) {
        std::cmp::Ordering::Less => -1,
        std::cmp::Ordering::Equal => 0,
        std::cmp::Ordering::Greater => 1,
    }
}

unsafe extern "C" fn query(_f: *const FdPublic, flags: *mut c_ulong) -> herr_t {
    if !flags.is_null() {
        // SAFETY: HDF5 passes a writable flags word.
        unsafe { *flags = FEATURES };
    }
    0
}

unsafe extern "C" fn get_eoa(f: *const FdPublic, _t: MemType) -> haddr_t {
    // SAFETY: an open file of this driver.
    unsafe { fd(f) }.eoa
}

unsafe extern "C" fn set_eoa(f: *mut FdPublic, _t: MemType, addr: haddr_t) -> herr_t {
    // SAFETY: an open file of this driver; HDF5 calls this under its lock.
    unsafe { (*f.cast::<Fd>()).eoa = addr };
    0
}

unsafe extern "C" fn get_eof(f: *const FdPublic, _t: MemType) -> haddr_t {
    // SAFETY: an open file of this driver.
    let fd = unsafe { fd(f) };
    fd.file.metadata().map(|m| m.len()).unwrap_or(0)
}

unsafe extern "C" fn get_handle(
    f: *mut FdPublic,
    _fapl: hid_t,
    handle: *mut *mut c_void,
) -> herr_t {
    if handle.is_null() {
        return -1;
    }
    // SAFETY: an open file of this driver; HDF5 reads the descriptor through the pointer (a
    // POSIX descriptor, as sec2 gives), which lives as long as the file.
    unsafe { *handle = (&raw mut (*f.cast::<Fd>()).raw).cast() };
    0
}

unsafe extern "C" fn read(
    f: *mut FdPublic,
    _t: MemType,
    _dxpl: hid_t,
    addr: haddr_t,
    size: usize,
    buf: *mut c_void,
) -> herr_t {
    if buf.is_null() || addr > MAXADDR || addr.checked_add(size as u64).is_none_or(|e| e > MAXADDR)
    {
        return -1;
    }
    // SAFETY: an open file of this driver; HDF5 passes `size` writable bytes at `buf`.
    let (fd, out) = unsafe {
        (
            fd(f),
            std::slice::from_raw_parts_mut(buf.cast::<u8>(), size),
        )
    };
    let mut done = 0;
    while done < size {
        match fd.file.read_at(&mut out[done..], addr + done as u64) {
            Ok(0) => {
                out[done..].fill(FILL); // past the end of the file
                break;
            }
            Ok(n) => done += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(_) => return -1,
        }
    }
    0
}

unsafe extern "C" fn write(
    _f: *mut FdPublic,
    _t: MemType,
    _dxpl: hid_t,
    _addr: haddr_t,
    _size: usize,
    _buf: *const c_void,
) -> herr_t {
    -1 // read-only
}

unsafe extern "C" fn truncate(_f: *mut FdPublic, _dxpl: hid_t, _closing: bool) -> herr_t {
    0 // read-only: nothing to do
}

unsafe extern "C" fn lock(f: *mut FdPublic, rw: bool) -> herr_t {
    // SAFETY: an open file of this driver.
    let fd = unsafe { fd(f) };
    let how = if rw { libc::LOCK_EX } else { libc::LOCK_SH };
    // SAFETY: flock on a descriptor this struct owns.
    let rc = unsafe { libc::flock(fd.file.as_raw_fd(), how | libc::LOCK_NB) };
    if rc < 0 && std::io::Error::last_os_error().raw_os_error() != Some(libc::ENOSYS) {
        return -1;
    }
    0
}

unsafe extern "C" fn unlock(f: *mut FdPublic) -> herr_t {
    // SAFETY: an open file of this driver.
    let fd = unsafe { fd(f) };
    // SAFETY: flock on a descriptor this struct owns.
    let rc = unsafe { libc::flock(fd.file.as_raw_fd(), libc::LOCK_UN) };
    if rc < 0 && std::io::Error::last_os_error().raw_os_error() != Some(libc::ENOSYS) {
        return -1;
    }
    0
}

unsafe extern "C" fn ctl(
    _f: *mut FdPublic,
    _op: u64,
    flags: u64,
    _input: *const c_void,
    _output: *mut *mut c_void,
) -> herr_t {
    // No operation is understood (as sec2).
    if flags & H5FD_CTL_FAIL_IF_UNKNOWN_FLAG != 0 {
        -1
    } else {
        0
    }
}
