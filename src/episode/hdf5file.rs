//! HDF5 files as a [`Tree`]: the episode format ([`open`]) and, through [`H5Tree`], LIBERO
//! demonstration files. Opening reads metadata only; a step is one hyperslab read.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use hdf5::types::{FloatSize, IntSize, TypeDescriptor, VarLenAscii, VarLenUnicode};
use hdf5::{Hyperslab, Selection, SliceOrIndex};
use ndarray::{ArrayD, IxDyn};

use super::chunks::{Decoder, Elem, Out, Pipeline};
use super::limits::check_size;
use super::tree::{is_kept_axis, is_per_step, Attr, Dtype, Node, OpenState, RowReads, Sel, Tree};
use super::{format, Episode, EpisodeError, Floats};

/// Opens an HDF5 episode file (FORMAT.md).
pub fn open(path: &Path) -> Result<Episode, EpisodeError> {
    open_tree(Arc::new(H5Tree::open(path)?))
}

/// The episode format over an open file.
pub fn open_tree(tree: Arc<H5Tree>) -> Result<Episode, EpisodeError> {
    let size = tree.file_size;
    let ep = format::parse(tree.clone(), size);
    tree.close();
    match ep {
        // A file cut short, opened past HDF5's check, that holds no episode it can read: what
        // HDF5 said of it at first says it best.
        Err(e) if tree.cut.is_some() => match &tree.refusal {
            Some((what, message)) => Err(EpisodeError::Hdf5 {
                path: tree.path.clone(),
                what: what.clone(),
                message: message.clone(),
            }),
            None => Err(e),
        },
        ep => ep,
    }
}

/// Values looked up once per key while a file is open, dropped when it closes.
#[derive(Debug)]
struct Memo<T>(std::sync::Mutex<std::collections::HashMap<String, T>>);

impl<T> Default for Memo<T> {
    fn default() -> Self {
        Memo(Default::default())
    }
}

impl<T: Clone> Memo<T> {
    fn get_or<E>(&self, key: &str, make: impl FnOnce() -> Result<T, E>) -> Result<T, E> {
        if let Some(v) = self.0.lock().unwrap_or_else(|e| e.into_inner()).get(key) {
            return Ok(v.clone());
        }
        // Not held while `make` runs: it may look other keys up.
        let v = make()?;
        self.0
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(key.to_string(), v.clone());
        Ok(v)
    }

    /// Drops every value and the table's memory (a cleared map would keep its capacity: a
    /// catalog of many closed files would hold it for each).
    fn clear(&self) {
        *self.0.lock().unwrap_or_else(|e| e.into_inner()) = Default::default();
    }

    fn forget(&self, key: &str) {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).remove(key);
    }
}

/// An open HDF5 file.
#[derive(Debug)]
pub struct H5Tree {
    path: PathBuf,
    /// Open while reads happen; closed after parsing (a catalog of thousands of files keeps
    /// none open) and reopened on the next read.
    file: std::sync::Mutex<Option<hdf5::File>>,
    /// Datasets and nodes looked up while the file is open: each is opened once (H5Dopen is
    /// most of the cost of reading an episode's metadata), dropped with the file.
    datasets: Memo<hdf5::Dataset>,
    nodes: Memo<Node>,
    /// Each group's sorted member names, listed at first use.
    members: Memo<Vec<String>>,
    /// Every attribute of a location, read at its first use.
    attrs: Memo<Vec<(String, Attr)>>,
    /// How the steps of each float dataset read so far are read (see [`StepPlan`]).
    plans: Memo<StepPlan>,
    /// How the file had to be opened (FORMAT.md, "Recordings that stopped"): in SWMR read
    /// mode (a writer has it, or had it when it died), or past HDF5's checks.
    state: std::sync::Mutex<OpenState>,
    /// Per-step datasets look this many steps long ([`Tree::limit_steps`]); `usize::MAX`: as
    /// they are.
    limit: std::sync::atomic::AtomicUsize,
    /// A reduced recording's datasets along its kept steps (`steps/kept`, the full tensors)
    /// look this many entries long ([`Tree::limit_kept`]); `usize::MAX`: as the step limit.
    kept_limit: std::sync::atomic::AtomicUsize,
    pub file_size: u64,
    /// When the file was last modified as it was opened: a reopen of a changed file is refused
    /// (its metadata no longer describes it) and the user told to reload; unless the file is
    /// one a writer extends (SWMR, steps limited to those it held whole): its steps stay.
    modified: Option<std::time::SystemTime>,
    /// The file's device and inode as opened: a file replaced under its name is another file.
    inode: Option<(u64, u64)>,
    /// How long the file's superblock says it is, where that is more than it is: the file is
    /// cut short.
    cut: Option<u64>,
    /// Why HDF5 refused to open the file as it is, where it did.
    refusal: Refusal,
}

fn h5err(path: &Path, what: impl Into<String>, e: hdf5::Error) -> EpisodeError {
    let msg = e.to_string();
    let message = if msg.contains("truncated file") {
        format!("the file is truncated ({msg})")
    } else if msg.contains("unable to lock file") {
        format!(
            "the file is locked by another process (a recorder still writing it?): open it again \
             once it is closed, or set HDF5_USE_FILE_LOCKING=FALSE to read it as it is ({msg})"
        )
    } else if msg.contains("file signature not found") {
        "not an HDF5 file (no HDF5 signature)".to_string()
    } else {
        msg
    };
    EpisodeError::Hdf5 {
        path: path.to_path_buf(),
        what: what.into(),
        message,
    }
}

fn float_size(s: FloatSize) -> usize {
    match s {
        FloatSize::U4 => 4,
        FloatSize::U8 => 8,
        #[allow(unreachable_patterns)]
        _ => 2,
    }
}

fn int_size(s: IntSize) -> usize {
    match s {
        IntSize::U1 => 1,
        IntSize::U2 => 2,
        IntSize::U4 => 4,
        IntSize::U8 => 8,
    }
}

fn dtype_of(desc: &TypeDescriptor) -> Dtype {
    match desc {
        TypeDescriptor::Float(s) => Dtype::Float(float_size(*s)),
        TypeDescriptor::Integer(s) => Dtype::Int(int_size(*s)),
        TypeDescriptor::Unsigned(s) => Dtype::UInt(int_size(*s)),
        TypeDescriptor::Boolean => Dtype::Bool,
        TypeDescriptor::FixedAscii(_)
        | TypeDescriptor::FixedUnicode(_)
        | TypeDescriptor::VarLenAscii
        | TypeDescriptor::VarLenUnicode => Dtype::Str,
        other => Dtype::Other(format!("{other}")),
    }
}

/// Reads a fixed-length string dataset or attribute as raw bytes (its in-memory layout is the
/// file's), split into `n` strings, NUL padding removed.
fn fixed_strings(
    id: hdf5_sys::h5i::hid_t,
    is_attr: bool,
    len: usize,
    n: usize,
) -> Result<Vec<String>, String> {
    use hdf5_sys::{h5a, h5d, h5p::H5P_DEFAULT, h5s::H5S_ALL, h5t};
    let total = len.checked_mul(n).ok_or("string array too large")?;
    let mut buf = vec![0u8; total.max(1)];
    let _guard = hdf5_sys::LOCK.lock();
    // SAFETY: `buf` holds n * len bytes, the size of n fixed-length strings of `len` bytes in
    // the file's own type, which is the memory type passed.
    let rc = unsafe {
        let ft = if is_attr {
            h5a::H5Aget_type(id)
        } else {
            h5d::H5Dget_type(id)
        };
        if ft < 0 {
            return Err("cannot get the string type".into());
        }
        let rc = if is_attr {
            h5a::H5Aread(id, ft, buf.as_mut_ptr().cast())
        } else {
            h5d::H5Dread(
                id,
                ft,
                H5S_ALL,
                H5S_ALL,
                H5P_DEFAULT,
                buf.as_mut_ptr().cast(),
            )
        };
        h5t::H5Tclose(ft);
        rc
    };
    if rc < 0 {
        return Err("cannot read the fixed-length strings".into());
    }
    Ok((0..n)
        .map(|i| {
            let s = &buf[i * len..(i + 1) * len];
            let end = s.iter().position(|&b| b == 0).unwrap_or(len);
            String::from_utf8_lossy(&s[..end]).trim_end().to_string()
        })
        .collect())
}

/// The most links a group may list: far beyond any episode or LIBERO file, and a bound on
/// what a corrupt link index can make the listing collect.
const MAX_MEMBERS: usize = 1 << 20;

/// A group's names as HDF5 lists them, in order, stopped with a message at a name listed
/// twice (a link index that loops: on corrupt files the listing could otherwise go round for
/// ever) or past `cap` names.
struct MemberList {
    names: std::collections::BTreeSet<String>,
    cap: usize,
}

impl MemberList {
    fn new(cap: usize) -> MemberList {
        MemberList {
            names: Default::default(),
            cap,
        }
    }

    fn add(&mut self, name: &str) -> Result<(), String> {
        if self.names.len() >= self.cap {
            return Err(format!(
                "more than {} links: refusing to list the rest",
                self.cap
            ));
        }
        if !self.names.insert(name.to_string()) {
            return Err(format!(
                "'{name}' is listed twice: the group's link index is corrupt"
            ));
        }
        Ok(())
    }
}

/// Opens a file read-only, with HDF5's evict-on-close: an object's metadata leaves the
/// library's cache when the object is closed, so the chunk index of a step dataset (its B-tree,
/// about 0.5 KB of memory per chunk, which the cache would keep while the file is open) goes as
/// soon as the reader has its chunk table, and memory does not grow with an episode's length.
///
/// A file HDF5 refuses as it is (FORMAT.md, "Recordings that stopped"): one a writer has open
/// in SWMR mode (a recorder writing it, or one that died) is opened in SWMR read mode (where
/// HDF5 does not allow evict-on-close); one a writer that is not SWMR had open when it died, or
/// that is shorter than its superblock says, is opened past those two checks (still read-only,
/// still behind HDF5's file lock: a writer that holds the file keeps it). The steps such a file
/// holds whole are counted by [`Tree::stored_steps`].
fn open_file(path: &Path, what: &str) -> Result<(hdf5::File, OpenState), EpisodeError> {
    open_file_why(path, what).map(|(f, s, _)| (f, s))
}

/// [`open_file`], with why HDF5 refused the file as it is, where it did.
/// Why HDF5 refused a file as it is: what was being done, and HDF5's words.
type Refusal = Option<(String, String)>;

fn open_file_why(
    path: &Path,
    what: &str,
) -> Result<(hdf5::File, OpenState, Refusal), EpisodeError> {
    let why = |e: &hdf5::Error| match h5err(path, what, e.clone()) {
        EpisodeError::Hdf5 { what, message, .. } => Some((what, message)),
        _ => None,
    };
    let evicting = hdf5::File::with_options()
        .with_fapl(|p| p.evict_on_close(true))
        .open(path);
    match evicting {
        Ok(f) => Ok((f, OpenState::Closed, None)),
        Err(e) => {
            let msg = e.to_string();
            // (The same file already open here in SWMR read mode: HDF5 shares it, and refuses
            // an open with other settings.)
            let held = msg.contains("unable to lock file")
                || msg.contains("already open for write")
                || msg.contains("evict-on-close value doesn't match")
                || msg.contains("SWMR read access flag not the same");
            let refused = msg.contains("already open for write")
                || msg.contains("truncated file")
                || msg.contains("not already open for SWMR");
            if held || refused {
                if let Ok(f) = open_refused(path, true) {
                    return Ok((f, OpenState::Swmr, why(&e)));
                }
            }
            if refused {
                if let Ok(f) = open_refused(path, false) {
                    return Ok((f, OpenState::Salvaged, why(&e)));
                }
            }
            Err(h5err(path, what, e))
        }
    }
}

/// How often HDF5 reads a piece of metadata whose checksum fails in SWMR read mode, before it
/// says so: a writer in the middle of writing it gives it right on a retry, a file cut short
/// or corrupt never does. HDF5 sleeps 1 ns before the second read and doubles the sleep before
/// each next one, so its default, 100, never ends on such a file; 24 sleep 17 ms in all.
const SWMR_READ_ATTEMPTS: u32 = 24;

/// Opens a file HDF5 refused as it is, read-only, through [`super::vfd`] (which reads past the
/// file's end as 0xFF, not zeros): `swmr`, in SWMR read mode (a file a SWMR writer has, or had,
/// open); else past the two checks of its superblock that refuse a file a writer left open or one
/// cut short, by HDF5's own file-access properties for that, `clear_status_flags` (what `h5clear
/// -s` sets; read-only, nothing is written) and `skip_eof_check`.
fn open_refused(path: &Path, swmr: bool) -> Result<hdf5::File, String> {
    use std::os::unix::ffi::OsStrExt;
    let name = std::ffi::CString::new(path.as_os_str().as_bytes()).map_err(|e| e.to_string())?;
    let driver = super::vfd::driver().ok_or("the file driver did not register")?;
    let _guard = hdf5_sys::LOCK.lock();
    // SAFETY: the library is initialised (an open was tried before, and the driver registered).
    // `fapl` is a new file access property list, closed below on every path; the two
    // properties are registered in the file access class (H5Pfapl.c) with the size of a C bool,
    // one byte, which `yes` is, and H5Pset copies the value. H5Fopen gets a NUL-terminated name;
    // its identifier is handed to `from_id`, which takes its one reference.
    unsafe {
        use hdf5_sys::{h5f, h5p};
        let fapl = h5p::H5Pcreate(*h5p::H5P_CLS_FILE_ACCESS);
        if fapl < 0 {
            return Err("cannot make a file access property list".into());
        }
        let mut yes: u8 = 1;
        let ok = h5p::H5Pset_driver(fapl, driver, std::ptr::null()) >= 0
            && if swmr {
                h5p::H5Pset_metadata_read_attempts(fapl, SWMR_READ_ATTEMPTS) >= 0
            } else {
                h5p::H5Pset(fapl, c"clear_status_flags".as_ptr(), (&raw mut yes).cast()) >= 0
                    && h5p::H5Pset(fapl, c"skip_eof_check".as_ptr(), (&raw mut yes).cast()) >= 0
                    && h5p::H5Pset_evict_on_close(fapl, 1) >= 0
            };
        let flags = if swmr {
            h5f::H5F_ACC_RDONLY | h5f::H5F_ACC_SWMR_READ
        } else {
            h5f::H5F_ACC_RDONLY
        };
        let fid = if ok {
            h5f::H5Fopen(name.as_ptr(), flags, fapl)
        } else {
            -1
        };
        h5p::H5Pclose(fapl);
        if fid < 0 {
            return Err("HDF5 refused it this way too".into());
        }
        hdf5::from_id::<hdf5::File>(fid).map_err(|e| e.to_string())
    }
}

/// How long a file's HDF5 superblock says the file is (its end-of-file address, plus the base
/// address), from the superblock's bytes (versions 0 to 3; at 0 or after a user block).
fn stored_eof(path: &Path) -> Option<u64> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).ok()?;
    let mut head = vec![0u8; 1 << 16];
    let n = f.read(&mut head).ok()?;
    head.truncate(n);
    let mut at = 0usize;
    while head.get(at..at + 8)? != super::sniff::HDF5_SIGNATURE {
        at = if at == 0 { 512 } else { at * 2 };
    }
    let sb = head.get(at..)?;
    let int = |off: usize, len: usize| -> Option<u64> {
        let b = sb.get(off..off + len)?;
        Some(b.iter().rev().fold(0u64, |a, &x| (a << 8) | u64::from(x)))
    };
    let version = *sb.get(8)?;
    let (o, base_at) = match version {
        0 => (usize::from(*sb.get(13)?), 24),
        1 => (usize::from(*sb.get(13)?), 28),
        2 | 3 => (usize::from(*sb.get(9)?), 12),
        _ => return None,
    };
    if !matches!(o, 2 | 4 | 8) {
        return None;
    }
    let base = int(base_at, o)?;
    // After the base address: the free-space info (v0, v1) or superblock extension (v2, v3)
    // address, then the end-of-file address.
    let eof = int(base_at + 2 * o, o)?;
    base.checked_add(eof)
}

impl H5Tree {
    pub fn open(path: &Path) -> Result<H5Tree, EpisodeError> {
        let meta = std::fs::metadata(path).map_err(|e| EpisodeError::io(path, e))?;
        let (file, state, refusal) = open_file_why(path, "opening the file")?;
        let cut = match state {
            OpenState::Closed => None,
            _ => stored_eof(path).filter(|&want| want > meta.len()),
        };
        use std::os::unix::fs::MetadataExt;
        Ok(H5Tree {
            path: path.to_path_buf(),
            file: std::sync::Mutex::new(Some(file)),
            datasets: Default::default(),
            nodes: Default::default(),
            attrs: Default::default(),
            members: Default::default(),
            plans: Default::default(),
            state: std::sync::Mutex::new(state),
            limit: std::sync::atomic::AtomicUsize::new(usize::MAX),
            kept_limit: std::sync::atomic::AtomicUsize::new(usize::MAX),
            file_size: meta.len(),
            modified: meta.modified().ok(),
            inode: Some((meta.dev(), meta.ino())),
            cut,
            refusal,
        })
    }

    /// The steps per-step datasets are cut to, if any.
    fn step_limit(&self) -> Option<usize> {
        let l = self.limit.load(std::sync::atomic::Ordering::Relaxed);
        (l != usize::MAX).then_some(l)
    }

    /// The length dataset `path`'s first axis is cut to, if any: the kept entries a reduced
    /// recording holds whole for its datasets along `steps/kept`, the steps for the others.
    fn limit_of(&self, path: &str) -> Option<usize> {
        if !is_per_step(path) {
            return None;
        }
        let k = self.kept_limit.load(std::sync::atomic::Ordering::Relaxed);
        if k != usize::MAX && is_kept_axis(path) {
            return Some(k);
        }
        self.step_limit()
    }

    fn state(&self) -> OpenState {
        *self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// How long the file's superblock says it is, where that is longer than it is.
    pub fn cut(&self) -> Option<(u64, u64)> {
        self.cut.map(|want| (self.file_size, want))
    }

    /// The open file, reopened if it was closed.
    fn handle(&self) -> Result<hdf5::File, EpisodeError> {
        let mut g = self.file.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(f) = g.as_ref() {
            return Ok(f.clone());
        }
        let changed = |message: String| EpisodeError::Hdf5 {
            path: self.path.clone(),
            what: "reopening the file".into(),
            message,
        };
        let now = std::fs::metadata(&self.path).map_err(|e| changed(e.to_string()))?;
        use std::os::unix::fs::MetadataExt;
        let same_file = self.inode == Some((now.dev(), now.ino()));
        // A file a writer extends keeps the steps it had (counted whole, and only those read).
        let extended = same_file && self.step_limit().is_some() && now.len() >= self.file_size;
        if !extended && (now.len() != self.file_size || now.modified().ok() != self.modified) {
            return Err(changed(
                "the file changed since it was opened: reload it (r in the inspector)".into(),
            ));
        }
        let (f, state) = open_file(&self.path, "reopening the file")?;
        *self.state.lock().unwrap_or_else(|e| e.into_inner()) = state;
        *g = Some(f.clone());
        Ok(f)
    }

    /// Closes the file until the next read.
    pub fn close(&self) {
        self.datasets.clear();
        self.nodes.clear();
        self.attrs.clear();
        self.members.clear();
        self.plans.clear();
        let mut g = self.file.lock().unwrap_or_else(|e| e.into_inner());
        *g = None;
    }

    /// Whether `path` names a link: H5Lexists, which is false where a parent is missing.
    /// (Not by listing the parent group: on corrupt files H5Literate can loop forever, which
    /// the mutation tests found; H5Lexists has not.)
    fn exists(&self, path: &str) -> bool {
        if path.is_empty() {
            return true;
        }
        match self.handle() {
            Ok(f) => f.link_exists(path),
            Err(_) => false,
        }
    }

    /// A group's members, sorted, listed once while the file is open.
    fn member_list(&self, group: &str) -> Result<Vec<String>, EpisodeError> {
        self.members.get_or(group, || self.list_members(group))
    }

    fn list_members(&self, group: &str) -> Result<Vec<String>, EpisodeError> {
        let file = self.handle()?;
        let g = if group.is_empty() {
            file.group("/")
        } else {
            file.group(group)
        }
        .map_err(|e| h5err(&self.path, format!("group '{group}'"), e))?;
        let mut list = MemberList::new(MAX_MEMBERS);
        g.iter_visit_default(|name, _| list.add(name).map_err(hdf5::Error::from))
            .map_err(|e| h5err(&self.path, format!("listing group '{group}'"), e))?;
        Ok(list.names.into_iter().collect())
    }

    /// A dataset, opened once while the file is open.
    fn dataset(&self, path: &str) -> Result<hdf5::Dataset, EpisodeError> {
        self.datasets.get_or(path, || self.open_dataset(path))
    }

    fn open_dataset(&self, path: &str) -> Result<hdf5::Dataset, EpisodeError> {
        // The file first: a reopen that fails says why, not "missing".
        let file = self.handle()?;
        if !self.exists(path) {
            return Err(EpisodeError::missing(
                &self.path,
                format!("dataset '{path}'"),
            ));
        }
        file.dataset(path)
            .map_err(|e| h5err(&self.path, format!("dataset '{path}'"), e))
    }

    /// Every attribute of a location.
    fn read_attrs(&self, path: &str) -> Result<Vec<(String, Attr)>, EpisodeError> {
        let loc = self.location(path)?;
        let names = loc
            .attr_names()
            .map_err(|e| h5err(&self.path, format!("attributes of '{path}'"), e))?;
        let mut out = Vec::with_capacity(names.len());
        for name in names {
            let value = match loc.attr(&name) {
                Ok(a) => read_attr(&a),
                Err(e) => Attr::Other(format!("<unreadable: {e}>")),
            };
            out.push((name, value));
        }
        Ok(out)
    }

    fn node_uncached(&self, path: &str) -> Result<Node, EpisodeError> {
        self.handle()?;
        if !self.exists(path) {
            return Ok(Node::Absent);
        }
        if path.is_empty() {
            return Ok(Node::Group);
        }
        let file = self.handle()?;
        let kind = file
            .loc_type_by_name(path)
            .map_err(|e| h5err(&self.path, format!("'{path}'"), e))?;
        if kind == hdf5::LocationType::Dataset {
            let ds = self.dataset(path)?;
            let dtype = ds
                .dtype()
                .and_then(|t| t.to_descriptor())
                .map(|d| dtype_of(&d))
                .unwrap_or_else(|e| Dtype::Other(format!("unreadable type: {e}")));
            let mut shape = ds.shape();
            if let (Some(limit), Some(t)) = (self.limit_of(path), shape.first_mut()) {
                *t = (*t).min(limit);
            }
            return Ok(Node::Dataset { shape, dtype });
        }
        if kind == hdf5::LocationType::Group {
            return Ok(Node::Group);
        }
        Err(EpisodeError::Hdf5 {
            path: self.path.clone(),
            what: format!("'{path}'"),
            message: "neither a group nor a dataset (a broken link?)".into(),
        })
    }

    fn location(&self, path: &str) -> Result<hdf5::Location, EpisodeError> {
        if path.is_empty() {
            return Ok((*self
                .handle()?
                .group("/")
                .map_err(|e| h5err(&self.path, "the root group", e))?)
            .clone());
        }
        let file = self.handle()?;
        if !self.exists(path) {
            return Err(EpisodeError::missing(&self.path, format!("'{path}'")));
        }
        let kind = file
            .loc_type_by_name(path)
            .map_err(|e| h5err(&self.path, format!("'{path}'"), e))?;
        match kind {
            hdf5::LocationType::Dataset => Ok((**self.dataset(path)?).clone()),
            _ => Ok((*file
                .group(path)
                .map_err(|e| h5err(&self.path, format!("group '{path}'"), e))?)
            .clone()),
        }
    }

    fn selection(&self, path: &str, shape: &[usize], sel: Sel) -> Result<Selection, EpisodeError> {
        match sel {
            Sel::All => Ok(Selection::All),
            Sel::Index(i) => {
                if shape.is_empty() || i >= shape[0] {
                    return Err(EpisodeError::invalid(
                        &self.path,
                        format!("dataset '{path}'"),
                        format!("index {i} along its first axis"),
                        format!("shape {shape:?}"),
                    ));
                }
                let mut parts = vec![SliceOrIndex::from(i)];
                parts.extend((1..shape.len()).map(|_| SliceOrIndex::from(..)));
                Ok(Selection::from(Hyperslab::from(parts)))
            }
        }
    }

    /// The element type of dataset `path`.
    fn type_of(&self, ds: &hdf5::Dataset, path: &str) -> Result<TypeDescriptor, EpisodeError> {
        ds.dtype()
            .and_then(|t| t.to_descriptor())
            .map_err(|e| h5err(&self.path, format!("type of dataset '{path}'"), e))
    }

    fn read_numeric<T>(
        &self,
        ds: &hdf5::Dataset,
        path: &str,
        sel: Sel,
    ) -> Result<ArrayD<T>, EpisodeError>
    where
        T: hdf5::H5Type,
    {
        let mut shape = ds.shape();
        let mut selection = self.selection(path, &shape, sel)?;
        if let (Sel::All, Some(limit)) = (sel, self.limit_of(path)) {
            if shape.first().is_some_and(|&t| t > limit) {
                // The steps the file holds whole, not those a writer had begun.
                shape[0] = limit;
                let mut parts = vec![SliceOrIndex::from(0..limit)];
                parts.extend((1..shape.len()).map(|_| SliceOrIndex::from(..)));
                selection = Selection::from(Hyperslab::from(parts));
            }
        }
        let out: Vec<usize> = match sel {
            Sel::All => shape.clone(),
            Sel::Index(_) => shape.iter().skip(1).copied().collect(),
        };
        check_size(&self.path, &format!("reading '{path}'"), &out, 8)?;
        ds.read_slice::<T, _, IxDyn>(selection)
            .map_err(|e| h5err(&self.path, format!("reading dataset '{path}'"), e))
    }
}

impl H5Tree {
    /// [`Tree::stored_steps`] for HDF5: a chunked dataset's chunks listed (`H5Dchunk_iter`; a
    /// listing cut short by a chunk index past the end of the file keeps the chunks it gave),
    /// a contiguous one's rows that lie in the file.
    fn stored_steps_of(&self, path: &str) -> Result<(usize, usize), EpisodeError> {
        let ds = self.dataset(path)?;
        let shape = ds.shape();
        let Some(&t) = shape.first() else {
            return Ok((0, 0));
        };
        if t == 0 || shape[1..].contains(&0) {
            return Ok((t, t)); // nothing to store per step
        }
        let size = self.file_size;
        match ds.layout() {
            hdf5::dataset::Layout::Chunked => {
                let Some(chunk) = ds.chunk() else {
                    return Ok((t, 0));
                };
                let cs = chunk.first().copied().unwrap_or(1).max(1);
                let mut have = vec![false; t.div_ceil(cs)];
                let file = self.handle()?;
                let small = SmallCache::new(file.id());
                let _ = ds.chunks_visit(|c| {
                    let first = c.offset.iter().skip(1).all(|&o| o == 0);
                    let k = (c.offset[0] as usize) / cs;
                    let inside =
                        c.size > 0 && c.addr.checked_add(c.size).is_some_and(|e| e <= size);
                    if first && inside {
                        if let Some(h) = have.get_mut(k) {
                            *h = true;
                        }
                    }
                    0
                });
                drop(small);
                let whole = have.iter().position(|&h| !h).unwrap_or(have.len());
                Ok((t, (whole * cs).min(t)))
            }
            hdf5::dataset::Layout::Contiguous => {
                let elem = ds.dtype().map(|d| d.size()).unwrap_or(1).max(1) as u64;
                let row: u64 = shape[1..].iter().map(|&x| x as u64).product::<u64>() * elem;
                let rows = match ds.offset() {
                    Some(at) if at < size => ((size - at) / row.max(1)).min(t as u64) as usize,
                    Some(_) => 0,
                    None => t, // never written: the fill value, which HDF5 gives for all
                };
                Ok((t, rows))
            }
            _ => Ok((t, t)),
        }
    }
}

/// How the steps of a float dataset are read: its chunks decoded by attnscope, outside the
/// HDF5 library's lock, or an ordinary HDF5 read of a block of steps.
#[derive(Debug, Clone)]
enum StepPlan {
    Direct(Arc<DirectPlan>),
    /// Other layouts (contiguous, compact, chunks that cut a step other than by whole layers),
    /// filters (fletcher32, szip, n-bit, scale-offset, ...), types (big-endian, non-IEEE),
    /// chunks never written (fill values): HDF5 reads the block, in the file's width (float16
    /// kept as float16) or converting to f32 or f64.
    Hdf5 {
        width: Elem,
    },
}

/// Where a chunk is stored.
#[derive(Debug, Clone, Copy)]
struct ChunkLoc {
    addr: u64,
    size: u64,
    /// Bit `i`: filter `i` of the pipeline was skipped for this chunk.
    mask: u32,
}

/// A chunked float dataset whose chunks each hold whole steps, filtered by gzip, shuffle and
/// lzf only: its chunk table, looked up once (one `H5Dchunk_iter`), and the file to read the
/// stored bytes from.
#[derive(Debug)]
struct DirectPlan {
    elem: Elem,
    pipeline: Pipeline,
    /// The dataset's rank, and the shape of one step.
    rank: usize,
    step_shape: Vec<usize>,
    /// Values in one step, and steps in one chunk.
    step_elems: usize,
    chunk_steps: usize,
    /// Chunks per step along the second axis (layers): 1 where a chunk holds whole steps; with
    /// more (π0-size steps, a layer per chunk), a chunk holds one step (`chunk_steps` = 1).
    parts: usize,
    /// Rows of the second axis in one part, and the values of one part (one chunk's share of a
    /// step).
    part_rows: usize,
    part_elems: usize,
    steps: usize,
    /// By chunk number: step chunk `k`, part `p` at `k * parts + p`.
    chunks: Vec<ChunkLoc>,
    /// Read with `pread`, without the HDF5 lock. `None`: the addresses did not check out
    /// against `H5Dread_chunk`, which then reads each chunk (under the lock).
    file: Option<std::fs::File>,
    /// For `H5Dread_chunk` reads.
    dataset: Option<hdf5::Dataset>,
}

/// The most bytes one read of adjacent chunks spans.
const MAX_SPAN: u64 = 8 << 20;

/// Chunks closer than this in the file are read in one call, the gap read and dropped.
const MAX_GAP: u64 = 4096;

impl H5Tree {
    /// How the steps of dataset `path` are read, decided at its first block read.
    fn step_plan(&self, path: &str) -> Result<StepPlan, EpisodeError> {
        self.plans.get_or(path, || {
            let plan = self.make_plan(path)?;
            if let StepPlan::Direct(p) = &plan {
                if p.dataset.is_none() {
                    // Read by pread from now on: the dataset is closed, and with it its chunk
                    // index leaves HDF5's cache (evict-on-close, see `open_file`).
                    self.datasets.forget(path);
                }
            }
            Ok(plan)
        })
    }

    fn make_plan(&self, path: &str) -> Result<StepPlan, EpisodeError> {
        let ds = self.dataset(path)?;
        let desc = self.type_of(&ds, path)?;
        let width = match desc {
            TypeDescriptor::Float(FloatSize::U8) => Elem::F64,
            TypeDescriptor::Float(FloatSize::U4) => Elem::F32,
            TypeDescriptor::Float(_) => Elem::F16,
            _ => Elem::F64,
        };
        let fallback = StepPlan::Hdf5 { width };
        // A file a writer has open: its chunks are read by HDF5, but for the steps it holds
        // whole (the limit), whose chunks a writer that only extends never moves.
        if self.state() == OpenState::Swmr && self.step_limit().is_none() {
            return Ok(fallback);
        }
        let Ok(dtype) = ds.dtype() else {
            return Ok(fallback);
        };
        // Only the IEEE little-endian types the decoder converts: H5Tequal with the native
        // type (x86-64 and aarch64 are little-endian) rules out big-endian and custom floats.
        let native = |d: hdf5::Result<hdf5::Datatype>| d.is_ok_and(|d| d == dtype);
        let elem = if native(hdf5::Datatype::from_type::<f32>()) {
            Elem::F32
        } else if native(hdf5::Datatype::from_type::<f64>()) {
            Elem::F64
        } else if native(hdf5::Datatype::from_type::<half::f16>()) {
            Elem::F16
        } else {
            return Ok(fallback);
        };
        let mut shape = ds.shape();
        let Some(chunk) = ds.chunk() else {
            return Ok(fallback);
        };
        if let (Some(limit), Some(t)) = (self.limit_of(path), shape.first_mut()) {
            *t = (*t).min(limit);
        }
        if shape.is_empty() || shape[0] == 0 || chunk.len() != shape.len() || chunk[0] == 0 {
            return Ok(fallback);
        }
        // Whole steps per chunk, or one step per chunk cut into whole rows of its first axis
        // (a layer, or a few, per chunk).
        let parts = if chunk[1..] == shape[1..] {
            1
        } else if shape.len() >= 2 && chunk[0] == 1 && chunk[1] > 0 && chunk[2..] == shape[2..] {
            shape[1].div_ceil(chunk[1])
        } else {
            return Ok(fallback);
        };
        let Some(pipeline) = Pipeline::of(&ds.filters()) else {
            return Ok(fallback);
        };
        let step_elems: usize = shape[1..].iter().product();
        let part_rows = if parts == 1 {
            shape.get(1).copied().unwrap_or(1)
        } else {
            chunk[1]
        };
        let part_elems = if parts == 1 {
            step_elems
        } else {
            part_rows * shape[2..].iter().product::<usize>()
        };
        let chunk_steps = chunk[0];
        let n_chunks = shape[0].div_ceil(chunk_steps) * parts;
        let limit = self.limit_of(path);
        let mut table: Vec<Option<ChunkLoc>> = vec![None; n_chunks];
        let mut odd = false;
        let file = self.handle()?;
        let small = SmallCache::new(file.id());
        let visited = ds.chunks_visit(|c| {
            let o0 = c.offset[0] as usize;
            let o1 = c.offset.get(1).copied().unwrap_or(0) as usize;
            let (k, p) = (
                o0 / chunk_steps,
                if parts == 1 { 0 } else { o1 / part_rows },
            );
            let whole = c.offset.iter().skip(2).all(|&o| o == 0)
                && o0.is_multiple_of(chunk_steps)
                && (parts > 1 && o1.is_multiple_of(part_rows) || parts == 1 && o1 == 0);
            if k * parts >= n_chunks && limit.is_some() {
                return 0; // past the steps held whole
            }
            match table.get_mut(k * parts + p) {
                Some(slot @ None) if whole => {
                    *slot = Some(ChunkLoc {
                        addr: c.addr,
                        size: c.size,
                        mask: c.filter_mask,
                    })
                }
                _ => odd = true,
            }
            0
        });
        drop(small);
        if visited.is_err() || odd {
            return Ok(fallback);
        }
        // Chunks never written hold the fill value: HDF5 knows it.
        let Some(chunks) = table.into_iter().collect::<Option<Vec<ChunkLoc>>>() else {
            return Ok(fallback);
        };
        // A table that points past the file is a corrupt file: HDF5 says so in its own words.
        if chunks.iter().any(|c| {
            c.size == 0
                || c.addr
                    .checked_add(c.size)
                    .is_none_or(|e| e > self.file_size)
        }) {
            return Ok(fallback);
        }
        let mut plan = DirectPlan {
            elem,
            pipeline,
            rank: shape.len(),
            step_shape: shape[1..].to_vec(),
            step_elems,
            chunk_steps,
            parts,
            part_rows,
            part_elems,
            steps: shape[0],
            chunks,
            file: None,
            dataset: None,
        };
        // The addresses are the library's; the bytes at them must be what H5Dread_chunk reads
        // (a user block, or a library that reports addresses otherwise, would differ).
        // An unfiltered chunk is checked by its first values (a row of a π0 layer, 1.7 KB, where
        // its whole stored bytes are 12 MB): the chunk starts with them.
        let first = plan.chunks[0];
        let es = elem.size() as u64;
        let chunk_elems: usize = chunk.iter().product();
        let by_hdf5 = if plan.unfiltered(0) && first.size == chunk_elems as u64 * es {
            let k = chunk[chunk.len() - 1].min(shape[shape.len() - 1]);
            first_values(&ds, elem, k)
        } else {
            read_chunk_hdf5(&ds, &chunk_offset(shape.len(), 0, 0), first.size)
        };
        let Ok(by_hdf5) = by_hdf5 else {
            return Ok(fallback);
        };
        let file = std::fs::File::open(&self.path).map_err(|e| EpisodeError::io(&self.path, e))?;
        let mut by_pread = vec![0u8; by_hdf5.len()];
        use std::os::unix::fs::FileExt;
        if file.read_exact_at(&mut by_pread, first.addr).is_ok() && by_pread == by_hdf5 {
            plan.file = Some(file);
        } else {
            plan.dataset = Some(ds);
        }
        Ok(StepPlan::Direct(Arc::new(plan)))
    }

    /// Steps `steps` of `path` by HDF5's own read: one hyperslab for the block.
    fn read_floats_hdf5(
        &self,
        path: &str,
        steps: std::ops::Range<usize>,
        width: Elem,
    ) -> Result<(Floats, Vec<usize>), EpisodeError> {
        let ds = self.dataset(path)?;
        let shape = ds.shape();
        if shape.is_empty() || steps.end > shape[0] {
            return Err(EpisodeError::invalid(
                &self.path,
                format!("dataset '{path}'"),
                format!("steps {}..{} along its first axis", steps.start, steps.end),
                format!("shape {shape:?}"),
            ));
        }
        let mut out = vec![steps.len()];
        out.extend(&shape[1..]);
        check_size(&self.path, &format!("reading '{path}'"), &out, width.size())?;
        let mut parts = vec![SliceOrIndex::from(steps.clone())];
        parts.extend((1..shape.len()).map(|_| SliceOrIndex::from(..)));
        let sel = Selection::from(Hyperslab::from(parts));
        let err = |e| h5err(&self.path, format!("reading dataset '{path}'"), e);
        let data = match width {
            Elem::F16 => Floats::F16(
                ds.read_slice::<half::f16, _, IxDyn>(sel)
                    .map_err(err)?
                    .into_raw_vec_and_offset()
                    .0,
            ),
            Elem::F32 => Floats::F32(
                ds.read_slice::<f32, _, IxDyn>(sel)
                    .map_err(err)?
                    .into_raw_vec_and_offset()
                    .0,
            ),
            Elem::F64 => Floats::F64(
                ds.read_slice::<f64, _, IxDyn>(sel)
                    .map_err(err)?
                    .into_raw_vec_and_offset()
                    .0,
            ),
        };
        Ok((data, shape[1..].to_vec()))
    }

    /// Steps `steps` of a dataset read by `plan`, in the file's width (float16 kept): the
    /// stored bytes of the chunks that hold them (adjacent chunks in one read), decoded outside
    /// the HDF5 library's lock, runs of chunks on several threads where the read is large and
    /// the caller is not a worker of a parallel map already. A run of unfiltered chunks is read
    /// straight into the output (one copy, as h5py's read makes).
    fn read_floats_direct(
        &self,
        path: &str,
        plan: &DirectPlan,
        steps: std::ops::Range<usize>,
    ) -> Result<Floats, EpisodeError> {
        let se = plan.step_elems;
        check_size(
            &self.path,
            &format!("reading '{path}'"),
            &[steps.len(), se],
            plan.elem.size(),
        )?;
        let n = steps.len() * se;
        if steps.end > plan.steps {
            return Err(EpisodeError::invalid(
                &self.path,
                format!("dataset '{path}'"),
                format!("steps {}..{} along its first axis", steps.start, steps.end),
                format!("{} steps", plan.steps),
            ));
        }
        let mut data = match plan.elem {
            Elem::F16 => Floats::F16(zeroed(n)),
            Elem::F32 => Floats::F32(zeroed(n)),
            Elem::F64 => Floats::F64(zeroed(n)),
        };
        if steps.is_empty() {
            return Ok(data);
        }
        let runs = plan.runs(&steps);
        let threads = if crate::par::in_worker() || n * plan.elem.size() < PAR_READ_BYTES {
            1
        } else {
            crate::par::threads().min(runs.len())
        };
        match &mut data {
            Floats::F16(d) => self.read_runs(path, plan, &steps, &runs, d, threads)?,
            Floats::F32(d) => self.read_runs(path, plan, &steps, &runs, d, threads)?,
            Floats::F64(d) => self.read_runs(path, plan, &steps, &runs, d, threads)?,
        }
        Ok(data)
    }

    /// [`Tree::row_reads`]: datasets read by a direct plan, in parts of whole chunks (a chunk
    /// per layer or few layers), or, stored unfiltered with whole steps per chunk, in runs of
    /// layers of at least [`ROW_READ_BYTES`] read by `pread`. Some rows of each map alone where
    /// every chunk is unfiltered and read by `pread`.
    fn row_reads_of(&self, path: &str) -> Result<Option<RowReads>, EpisodeError> {
        let StepPlan::Direct(plan) = self.step_plan(path)? else {
            return Ok(None);
        };
        let rows = plan.step_shape.first().copied().unwrap_or(0);
        if plan.rank != 5 || rows == 0 || plan.step_shape[2] != plan.step_shape[3] {
            return Ok(None);
        }
        let es = plan.elem.size() as u64;
        let chunk_elems = if plan.parts > 1 {
            plan.part_elems
        } else {
            plan.chunk_steps * plan.step_elems
        };
        let raw = plan.file.is_some()
            && (0..plan.chunks.len()).all(|c| {
                // An edge part (cut short) is stored at the full chunk's size.
                plan.unfiltered(c) && plan.chunks[c].size == chunk_elems as u64 * es
            });
        if plan.parts > 1 {
            return Ok(Some(RowReads {
                elem: plan.elem,
                unit: plan.part_rows,
                token_rows: raw,
            }));
        }
        if !raw {
            return Ok(None);
        }
        let row_bytes = (plan.step_elems / rows) * plan.elem.size();
        Ok(Some(RowReads {
            elem: plan.elem,
            unit: (ROW_READ_BYTES / row_bytes.max(1)).clamp(1, rows),
            token_rows: true,
        }))
    }

    /// [`Tree::read_rows`] by a direct plan.
    fn read_rows_direct<T: Decoded>(
        &self,
        path: &str,
        entry: usize,
        rows: std::ops::Range<usize>,
        tokens: Option<&[usize]>,
        out: &mut [T],
    ) -> Result<bool, EpisodeError> {
        let StepPlan::Direct(plan) = self.step_plan(path)? else {
            return Ok(false);
        };
        let all = plan.step_shape.first().copied().unwrap_or(0);
        let row_elems = plan.step_elems / all.max(1);
        let n = plan.step_shape.get(3).copied().unwrap_or(0);
        let k = tokens.map_or(n, <[usize]>::len);
        let want = rows.len() * row_elems / n.max(1) * k;
        if plan.rank != 5
            || entry >= plan.steps
            || rows.start >= rows.end
            || rows.end > all
            || out.len() != want
            || std::mem::size_of::<T>() != plan.elem.size()
            || tokens.is_some_and(|t| t.iter().any(|&i| i >= n))
        {
            return Ok(false);
        }
        let steps = entry..entry + 1;
        let es = plan.elem.size() as u64;
        let fail = |k0: usize, e: std::io::Error| EpisodeError::Hdf5 {
            path: self.path.clone(),
            what: format!(
                "reading dataset '{path}' (the chunk of steps {}..{})",
                k0 * plan.chunk_steps,
                ((k0 + 1) * plan.chunk_steps).min(plan.steps)
            ),
            message: format!("its stored bytes could not be read ({e}): is the file truncated?"),
        };
        // Where each layer of the run starts in the file, where chunks are unfiltered.
        let raw_at = |l: usize| -> Option<u64> {
            if plan.parts > 1 {
                let c = entry * plan.parts + l / plan.part_rows;
                let loc = plan.chunks[c];
                let exact = plan.unfiltered(c) && loc.size == (plan.part_elems as u64) * es;
                exact.then(|| loc.addr + ((l % plan.part_rows) * row_elems) as u64 * es)
            } else {
                let c = entry / plan.chunk_steps;
                let loc = plan.chunks[c];
                let whole = (plan.chunk_steps * plan.step_elems) as u64 * es;
                let within = (entry - c * plan.chunk_steps) * plan.step_elems + l * row_elems;
                (plan.unfiltered(c) && loc.size == whole).then(|| loc.addr + within as u64 * es)
            }
        };
        let Some(file) = &plan.file else {
            if tokens.is_some() || plan.parts == 1 {
                return Ok(false);
            }
            return self.read_parts(path, &plan, &steps, &rows, out);
        };
        use std::os::unix::fs::FileExt;
        if let Some(idx) = tokens {
            // The rows of the tokens of each map, runs of consecutive ones in one read each.
            let mut runs: Vec<(usize, usize)> = Vec::new();
            for &t in idx {
                match runs.last_mut() {
                    Some((s, len)) if *s + *len == t => *len += 1,
                    _ => runs.push((t, 1)),
                }
            }
            let maps = row_elems / (n * n).max(1);
            let bytes = T::bytes_mut(out);
            let mut w = 0;
            for l in rows.clone() {
                let Some(at) = raw_at(l) else {
                    return Ok(false);
                };
                for h in 0..maps {
                    let map = at + (h * n * n) as u64 * es;
                    for &(s, len) in &runs {
                        let nb = len * n * es as usize;
                        file.read_exact_at(&mut bytes[w..w + nb], map + (s * n) as u64 * es)
                            .map_err(|e| fail(entry / plan.chunk_steps, e))?;
                        w += nb;
                    }
                }
            }
            return Ok(true);
        }
        if plan.parts > 1 {
            return self.read_parts(path, &plan, &steps, &rows, out);
        }
        // Whole steps per chunk, unfiltered: the rows' bytes straight from the file.
        let Some(at) = raw_at(rows.start) else {
            return Ok(false);
        };
        file.read_exact_at(T::bytes_mut(out), at)
            .map_err(|e| fail(entry / plan.chunk_steps, e))?;
        Ok(true)
    }

    /// Layers `rows` of entry `steps.start`, a part (chunk) per layer or few, read and decoded;
    /// `false` for layers that cut a chunk.
    fn read_parts<T: Decoded>(
        &self,
        path: &str,
        plan: &DirectPlan,
        steps: &std::ops::Range<usize>,
        rows: &std::ops::Range<usize>,
        out: &mut [T],
    ) -> Result<bool, EpisodeError> {
        let pr = plan.part_rows;
        let all = plan.step_shape.first().copied().unwrap_or(0);
        if !rows.start.is_multiple_of(pr) || (!rows.end.is_multiple_of(pr) && rows.end != all) {
            return Ok(false);
        }
        let first = steps.start * plan.parts;
        let range = first + rows.start / pr..first + rows.end.div_ceil(pr);
        let runs = plan.runs_in(range, steps);
        self.read_runs(path, plan, steps, &runs, out, 1)?;
        Ok(true)
    }

    /// Reads and decodes `runs` into `out` (the block's values), on up to `threads` threads.
    fn read_runs<T: Decoded>(
        &self,
        path: &str,
        plan: &DirectPlan,
        steps: &std::ops::Range<usize>,
        runs: &[Run],
        out: &mut [T],
        threads: usize,
    ) -> Result<(), EpisodeError> {
        // Each run's part of the output: disjoint, in order.
        let mut parts: Vec<&mut [T]> = Vec::with_capacity(runs.len());
        let mut rest = out;
        let mut at = 0;
        for r in runs {
            let (_, tail) = rest.split_at_mut(r.out.start - at);
            let (mine, tail) = tail.split_at_mut(r.out.len());
            parts.push(mine);
            rest = tail;
            at = r.out.end;
        }
        if threads <= 1 {
            for (r, part) in runs.iter().zip(parts) {
                self.read_run(path, plan, steps, r, part)?;
            }
            return Ok(());
        }
        let jobs: Vec<std::sync::Mutex<Option<&mut [T]>>> = parts
            .into_iter()
            .map(|p| std::sync::Mutex::new(Some(p)))
            .collect();
        let next = std::sync::atomic::AtomicUsize::new(0);
        let failed: std::sync::Mutex<Option<(usize, EpisodeError)>> = Default::default();
        std::thread::scope(|s| {
            let work = || loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let Some(job) = jobs.get(i) else { break };
                if failed.lock().unwrap_or_else(|e| e.into_inner()).is_some() {
                    break;
                }
                let part = job
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .take()
                    .expect("each run taken once");
                if let Err(e) = self.read_run(path, plan, steps, &runs[i], part) {
                    let mut f = failed.lock().unwrap_or_else(|e| e.into_inner());
                    // The first run in order that failed is the one reported.
                    if f.as_ref().is_none_or(|(j, _)| i < *j) {
                        *f = Some((i, e));
                    }
                }
            };
            for _ in 1..threads {
                // No thread from the system: this one does the work alone.
                let _ = std::thread::Builder::new().spawn_scoped(s, work);
            }
            work();
        });
        match failed.into_inner().unwrap_or_else(|e| e.into_inner()) {
            Some((_, e)) => Err(e),
            None => Ok(()),
        }
    }

    /// One run of adjacent chunks into `out` (its share of the block).
    fn read_run<T: Decoded>(
        &self,
        path: &str,
        plan: &DirectPlan,
        steps: &std::ops::Range<usize>,
        run: &Run,
        out: &mut [T],
    ) -> Result<(), EpisodeError> {
        let cs = plan.chunk_steps;
        let fail = |c: usize, message: String| {
            let k = c / plan.parts;
            let part = if plan.parts > 1 {
                format!(", part {} of {}", c % plan.parts, plan.parts)
            } else {
                String::new()
            };
            EpisodeError::Hdf5 {
                path: self.path.clone(),
                what: format!(
                    "reading dataset '{path}' (the chunk of steps {}..{}{part})",
                    k * cs,
                    ((k + 1) * cs).min(plan.steps)
                ),
                message,
            }
        };
        let first = plan.chunks[run.chunks.start];
        let last = plan.chunks[run.chunks.end - 1];
        let (start, end) = (first.addr, last.addr + last.size);
        let truncated = |c: usize, e: std::io::Error| {
            fail(
                c,
                format!("its stored bytes could not be read ({e}): is the file truncated?"),
            )
        };
        // Unfiltered chunks, one after the other in the file, each holding exactly its share
        // of the output: read straight into it.
        if let (Some(file), true) = (&plan.file, run.raw) {
            use std::os::unix::fs::FileExt;
            return file
                .read_exact_at(T::bytes_mut(out), start)
                .map_err(|e| truncated(run.chunks.start, e));
        }
        let bytes = match (&plan.file, &plan.dataset) {
            (Some(file), _) => {
                use std::os::unix::fs::FileExt;
                let mut b = vec![0u8; (end - start) as usize];
                file.read_exact_at(&mut b, start)
                    .map_err(|e| truncated(run.chunks.start, e))?;
                b
            }
            (None, Some(ds)) => {
                let c = run.chunks.start;
                let (k, p) = (c / plan.parts, c % plan.parts);
                let row = if plan.parts > 1 {
                    p * plan.part_rows
                } else {
                    0
                };
                read_chunk_hdf5(ds, &chunk_offset(plan.rank, k * cs, row), first.size)
                    .map_err(|m| fail(c, m))?
            }
            (None, None) => unreachable!("a direct plan reads by pread or by HDF5"),
        };
        let chunk_elems = if plan.parts > 1 {
            plan.part_elems
        } else {
            cs * plan.step_elems
        };
        DECODER.with_borrow_mut(|dec| -> Result<(), EpisodeError> {
            let mut written = 0;
            for c in run.chunks.clone() {
                let loc = plan.chunks[c];
                let off = (loc.addr - start) as usize;
                let stored = &bytes[off..off + loc.size as usize];
                let (skip, len) = plan.share(c, steps);
                let decode = |o: Out| {
                    dec.decode(stored, &plan.pipeline, loc.mask, plan.elem, chunk_elems, o)
                };
                decode_part(&mut out[written..written + len], skip, T::out, decode)
                    .map_err(|e| fail(c, e.0))?;
                written += len;
            }
            Ok(())
        })
    }
}

/// Reads of at least this many bytes have their runs of chunks read and decoded on several
/// threads (π0's step: 434 MB; BAKU's blocks of steps, at most 2 MB, stay on their worker).
const PAR_READ_BYTES: usize = 4 << 20;

/// A part of a step read on its own ([`Tree::read_rows`]) from whole-step unfiltered chunks
/// spans at least this many bytes (a π0 layer of attention: 12 MB, one layer a read).
const ROW_READ_BYTES: usize = 1 << 20;

/// Chunks read in one call, and the part of the block's output they fill.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Run {
    /// Chunk numbers (into the plan's table).
    chunks: std::ops::Range<usize>,
    /// Values of the block's output.
    out: std::ops::Range<usize>,
    /// Every chunk unfiltered, exactly its share of the output, and adjacent in the file: the
    /// run's bytes are the output's.
    raw: bool,
}

impl DirectPlan {
    /// The chunk numbers that hold `steps`, in order.
    fn chunk_range(&self, steps: &std::ops::Range<usize>) -> std::ops::Range<usize> {
        let cs = self.chunk_steps;
        let (k0, k1) = (steps.start / cs, (steps.end - 1) / cs);
        k0 * self.parts..(k1 + 1) * self.parts
    }

    /// Of chunk `c`'s values, how many to skip and how many go to the block of `steps`.
    fn share(&self, c: usize, steps: &std::ops::Range<usize>) -> (usize, usize) {
        let se = self.step_elems;
        if self.parts > 1 {
            // One step per chunk; the last part of a step may be cut (an edge chunk).
            let p = c % self.parts;
            let len = self.part_elems.min(se - p * self.part_elems);
            return (0, len);
        }
        let cs = self.chunk_steps;
        let c_first = c * cs;
        let a = steps.start.max(c_first);
        let b = steps.end.min(c_first + cs);
        ((a - c_first) * se, (b - a) * se)
    }

    /// Whether chunk `c` is stored unfiltered (no filter in its pipeline that it did not skip).
    fn unfiltered(&self, c: usize) -> bool {
        let mask = self.chunks[c].mask;
        (0..self.pipeline.0.len()).all(|i| i < 32 && mask & (1 << i) != 0)
    }

    /// The runs of the block `steps`: adjacent chunks close together in the file (at most
    /// [`MAX_SPAN`] bytes, gaps of at most [`MAX_GAP`]) in one read each.
    fn runs(&self, steps: &std::ops::Range<usize>) -> Vec<Run> {
        self.runs_in(self.chunk_range(steps), steps)
    }

    /// The runs of chunks `range` (of the block `steps`), filling an output from its start.
    fn runs_in(&self, range: std::ops::Range<usize>, steps: &std::ops::Range<usize>) -> Vec<Run> {
        let es = self.elem.size();
        let mut out: Vec<Run> = Vec::new();
        let mut at = 0;
        let mut c = range.start;
        while c < range.end {
            let first = self.chunks[c];
            let (skip, len) = self.share(c, steps);
            let exact = |c: usize, skip: usize, len: usize| {
                skip == 0 && self.unfiltered(c) && self.chunks[c].size == (len * es) as u64
            };
            let mut run = Run {
                chunks: c..c + 1,
                out: at..at + len,
                raw: exact(c, skip, len),
            };
            let mut end = first.addr + first.size;
            if self.file.is_some() {
                while run.chunks.end < range.end {
                    let j = run.chunks.end;
                    let next = self.chunks[j];
                    let close = next.addr >= end && next.addr - end <= MAX_GAP;
                    if !close || next.addr + next.size - first.addr > MAX_SPAN {
                        break;
                    }
                    let (s, l) = self.share(j, steps);
                    run.raw = run.raw && next.addr == end && exact(j, s, l);
                    end = next.addr + next.size;
                    run.chunks.end += 1;
                    run.out.end += l;
                }
            }
            at = run.out.end;
            c = run.chunks.end;
            out.push(run);
        }
        out
    }
}

/// `n` zero values (all bits 0), from memory the system hands over zeroed (no pass to clear
/// it); a buffer of [`HUGE_BYTES`] or more asks for transparent huge pages, as NumPy does for
/// its large arrays: a π0 step's 434 MB then faults in 2 MB at a time instead of 4 KB (about
/// a fifth of reading it, measured, went to faulting it in page by page).
pub fn zeroed<T: Decoded>(n: usize) -> Vec<T> {
    let bytes = n.saturating_mul(std::mem::size_of::<T>());
    if n == 0 || bytes < HUGE_BYTES {
        return vec![T::default(); n];
    }
    let layout = std::alloc::Layout::array::<T>(n).expect("a size check_size allowed");
    // SAFETY: `layout` has a non-zero size; alloc_zeroed returns memory of that layout, all
    // bits 0 (or null, handled). All-zero bits are a valid value of every Decoded type (0.0),
    // so the Vec's `n` values are initialised; it owns the allocation with the same layout
    // (capacity `n`, as Vec's own allocation would have it) and frees it.
    unsafe {
        let p = std::alloc::alloc_zeroed(layout);
        if p.is_null() {
            std::alloc::handle_alloc_error(layout);
        }
        // Advice only: where the kernel does not take it, pages are 4 KB as before.
        let page = 4096usize;
        let start = (p as usize).div_ceil(page) * page;
        let end = (p as usize + bytes) / page * page;
        if end > start {
            libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE);
        }
        Vec::from_raw_parts(p.cast::<T>(), n, n)
    }
}

/// Buffers at least this large ask for huge pages.
const HUGE_BYTES: usize = 4 << 20;

/// An output element type of the decoder: float16, f32, f64.
pub trait Decoded: Copy + Default + Send + Sync {
    fn out(x: &mut [Self]) -> Out<'_>;
    /// The values' bytes, as the file stores them (little-endian, the machine's order).
    fn bytes_mut(x: &mut [Self]) -> &mut [u8];
}

macro_rules! decoded {
    ($t:ty, $variant:ident) => {
        impl Decoded for $t {
            fn out(x: &mut [Self]) -> Out<'_> {
                Out::$variant(x)
            }
            fn bytes_mut(x: &mut [Self]) -> &mut [u8] {
                let n = std::mem::size_of_val(x);
                // SAFETY: `$t` is a plain IEEE float (half::f16 is a transparent u16): every
                // byte pattern is a valid value, it has no padding, and u8 has alignment 1; the
                // slice covers exactly the values' bytes. Only little-endian targets read here
                // (`make_plan` takes the direct path for the native float types alone).
                unsafe { std::slice::from_raw_parts_mut(x.as_mut_ptr().cast::<u8>(), n) }
            }
        }
    };
}
decoded!(half::f16, F16);
decoded!(f32, F32);
decoded!(f64, F64);

thread_local! {
    /// Each reading thread's inflater and scratch buffers, kept between blocks.
    static DECODER: std::cell::RefCell<Decoder> = std::cell::RefCell::new(Decoder::default());
}

/// The offset of the chunk that starts at step `first_step` and row `first_row` of the second
/// axis.
fn chunk_offset(rank: usize, first_step: usize, first_row: usize) -> Vec<u64> {
    let mut o = vec![0u64; rank];
    o[0] = first_step as u64;
    if rank > 1 {
        o[1] = first_row as u64;
    }
    o
}

/// The file's HDF5 metadata cache held small while it lives, restored after: listing a long
/// episode's chunk index loads every node of its B-tree, and the cache (adaptive, up to
/// 32 MiB, which counts a node by its size on disk, a tenth of what it takes in memory) would
/// keep them all. Small, it evicts each node once the listing has moved past it.
struct SmallCache {
    file: hdf5_sys::h5i::hid_t,
    old: Option<hdf5_sys::h5ac::H5AC_cache_config_t>,
}

impl SmallCache {
    fn new(file: hdf5_sys::h5i::hid_t) -> SmallCache {
        use hdf5_sys::h5ac::{H5AC_cache_config_t, H5AC__CURR_CACHE_CONFIG_VERSION};
        let _guard = hdf5_sys::LOCK.lock();
        // SAFETY: H5AC_cache_config_t is a plain C struct (integers, doubles, a char array);
        // all zeros is a valid value to fill in. H5Fget_mdc_config reads `version` and writes
        // the rest; H5Fset_mdc_config validates the whole config and changes nothing when it
        // refuses it (HDF5's documented contract). `file` is an open file identifier.
        unsafe {
            let mut cfg: H5AC_cache_config_t = std::mem::zeroed();
            cfg.version = H5AC__CURR_CACHE_CONFIG_VERSION;
            if hdf5_sys::h5f::H5Fget_mdc_config(file, &mut cfg) < 0 {
                return SmallCache { file, old: None };
            }
            let old = cfg;
            cfg.set_initial_size = 1;
            cfg.initial_size = 64 << 10;
            cfg.min_size = 32 << 10;
            cfg.max_size = 64 << 10;
            let ok = hdf5_sys::h5f::H5Fset_mdc_config(file, &cfg) >= 0;
            SmallCache {
                file,
                old: ok.then_some(old),
            }
        }
    }
}

impl Drop for SmallCache {
    fn drop(&mut self) {
        if let Some(mut old) = self.old.take() {
            let _guard = hdf5_sys::LOCK.lock();
            old.set_initial_size = 1;
            old.initial_size = old.initial_size.clamp(old.min_size, old.max_size);
            // SAFETY: as in `new`: the config the library gave, restored on the same file.
            unsafe {
                hdf5_sys::h5f::H5Fset_mdc_config(self.file, &old);
            }
        }
    }
}

/// The first `k` values along the last axis at index 0 of every other axis, as HDF5 reads
/// them, as bytes (native little-endian floats of type `elem`: the file's bytes of an
/// unfiltered chunk that starts there).
fn first_values(ds: &hdf5::Dataset, elem: Elem, k: usize) -> Result<Vec<u8>, String> {
    let rank = ds.ndim();
    let mut parts: Vec<SliceOrIndex> = (0..rank.saturating_sub(1))
        .map(|_| SliceOrIndex::from(0..1))
        .collect();
    parts.push(SliceOrIndex::from(0..k));
    let sel = Selection::from(Hyperslab::from(parts));
    let e = |e: hdf5::Error| e.to_string();
    Ok(match elem {
        Elem::F16 => {
            let v = ds.read_slice::<half::f16, _, IxDyn>(sel).map_err(e)?;
            v.iter().flat_map(|x| x.to_le_bytes()).collect()
        }
        Elem::F32 => {
            let v = ds.read_slice::<f32, _, IxDyn>(sel).map_err(e)?;
            v.iter().flat_map(|x| x.to_le_bytes()).collect()
        }
        Elem::F64 => {
            let v = ds.read_slice::<f64, _, IxDyn>(sel).map_err(e)?;
            v.iter().flat_map(|x| x.to_le_bytes()).collect()
        }
    })
}

/// A chunk's stored bytes as `H5Dread_chunk` reads them (no filter undone).
fn read_chunk_hdf5(ds: &hdf5::Dataset, offset: &[u64], size: u64) -> Result<Vec<u8>, String> {
    let mut buf = vec![0u8; usize::try_from(size).map_err(|_| "chunk too large")?];
    let mut filters: u32 = 0;
    let mut n: usize = buf.len();
    let _guard = hdf5_sys::LOCK.lock();
    // SAFETY: `offset` has one entry per dimension of the dataset (the callers build it from
    // its rank) and names a chunk boundary; `buf` is `n` writable bytes, and H5Dread_chunk2
    // writes nothing when `*buf_size` is smaller than the chunk (it then sets `n` to the size
    // needed). `filters` is a plain out-parameter. HDF5 2.0's documented contract.
    let rc = unsafe {
        hdf5_sys::h5d::H5Dread_chunk2(
            ds.id(),
            hdf5_sys::h5p::H5P_DEFAULT,
            offset.as_ptr(),
            &mut filters,
            buf.as_mut_ptr().cast(),
            &mut n,
        )
    };
    if rc < 0 || n != buf.len() {
        return Err(format!("H5Dread_chunk failed (rc {rc}, {n} bytes)"));
    }
    Ok(buf)
}

/// One value for a scalar attribute, all of them otherwise. An empty attribute (h5py's
/// `Empty`, a null dataspace) has no value: shown as `<empty>`, never indexed.
fn one_or_all<T>(
    v: Vec<T>,
    scalar: bool,
    one: impl FnOnce(T) -> Attr,
    all: impl FnOnce(Vec<T>) -> Attr,
) -> Result<Attr, String> {
    if scalar {
        Ok(v.into_iter()
            .next()
            .map(one)
            .unwrap_or_else(|| Attr::Other("<empty>".into())))
    } else {
        Ok(all(v))
    }
}

/// A variable-length string attribute or dataset, UTF-8 or ASCII, as h5py writes them.
fn var_len_strings(c: &hdf5::Container, unicode: bool) -> hdf5::Result<Vec<String>> {
    Ok(if unicode {
        c.read_raw::<VarLenUnicode>()?
            .iter()
            .map(|s| s.as_str().to_string())
            .collect()
    } else {
        c.read_raw::<VarLenAscii>()?
            .iter()
            .map(|s| s.as_str().to_string())
            .collect()
    })
}

fn read_attr(a: &hdf5::Attribute) -> Attr {
    let desc = match a.dtype().and_then(|t| t.to_descriptor()) {
        Ok(d) => d,
        Err(e) => return Attr::Other(format!("<unreadable: {e}>")),
    };
    let n = a.shape().iter().product::<usize>();
    let scalar = a.is_scalar() || n == 1 && a.ndim() <= 1;
    let e = |e: hdf5::Error| e.to_string();
    let res = match &desc {
        TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) => a
            .read_raw::<i64>()
            .map_err(e)
            .and_then(|v| one_or_all(v, scalar, Attr::Int, Attr::Ints)),
        TypeDescriptor::Float(_) => a
            .read_raw::<f64>()
            .map_err(e)
            .and_then(|v| one_or_all(v, scalar, Attr::Float, Attr::Floats)),
        TypeDescriptor::Boolean => a.read_raw::<bool>().map_err(e).and_then(|v| {
            one_or_all(v, scalar, Attr::Bool, |v| {
                Attr::Ints(v.into_iter().map(i64::from).collect())
            })
        }),
        TypeDescriptor::VarLenUnicode | TypeDescriptor::VarLenAscii => {
            var_len_strings(a, desc == TypeDescriptor::VarLenUnicode)
                .map_err(e)
                .and_then(|v| one_or_all(v, scalar, Attr::Str, Attr::Strs))
        }
        TypeDescriptor::FixedAscii(len) | TypeDescriptor::FixedUnicode(len) => {
            fixed_strings(a.id(), true, *len, n.max(1))
                .and_then(|v| one_or_all(v, scalar, Attr::Str, Attr::Strs))
        }
        other => Ok(Attr::Other(format!("<{other}>"))),
    };
    res.unwrap_or_else(|e| Attr::Other(format!("<unreadable: {e}>")))
}

impl Tree for H5Tree {
    fn file(&self) -> &Path {
        &self.path
    }

    fn node(&self, path: &str) -> Result<Node, EpisodeError> {
        self.nodes.get_or(path, || self.node_uncached(path))
    }

    fn members(&self, group: &str) -> Result<Vec<String>, EpisodeError> {
        self.member_list(group)
    }

    fn attrs(&self, path: &str) -> Result<Vec<(String, Attr)>, EpisodeError> {
        self.attrs.get_or(path, || self.read_attrs(path))
    }

    fn read_f64(&self, path: &str, sel: Sel) -> Result<ArrayD<f64>, EpisodeError> {
        let ds = self.dataset(path)?;
        let desc = self.type_of(&ds, path)?;
        match desc {
            TypeDescriptor::Boolean => {
                Ok(self.read_numeric::<bool>(&ds, path, sel)?.mapv(f64::from))
            }
            // float16/32/64 alike: HDF5 widens into the f64 buffer as it reads (exact), with
            // no second buffer of the file's type and no pass to convert it.
            TypeDescriptor::Float(_) => self.read_numeric::<f64>(&ds, path, sel),
            TypeDescriptor::Integer(_) => {
                Ok(self.read_numeric::<i64>(&ds, path, sel)?.mapv(|x| x as f64))
            }
            TypeDescriptor::Unsigned(_) => {
                Ok(self.read_numeric::<u64>(&ds, path, sel)?.mapv(|x| x as f64))
            }
            other => Err(EpisodeError::invalid(
                &self.path,
                format!("dataset '{path}'"),
                "numbers (float, int or bool)",
                format!("{other}"),
            )),
        }
    }

    fn read_floats(
        &self,
        path: &str,
        steps: std::ops::Range<usize>,
    ) -> Result<(Floats, Vec<usize>), EpisodeError> {
        match self.step_plan(path)? {
            StepPlan::Direct(plan) => Ok((
                self.read_floats_direct(path, &plan, steps)?,
                plan.step_shape.clone(),
            )),
            StepPlan::Hdf5 { width } => self.read_floats_hdf5(path, steps, width),
        }
    }

    fn row_reads(&self, path: &str) -> Result<Option<RowReads>, EpisodeError> {
        self.row_reads_of(path)
    }

    fn read_rows(
        &self,
        path: &str,
        entry: usize,
        rows: std::ops::Range<usize>,
        tokens: Option<&[usize]>,
        out: Out<'_>,
    ) -> Result<bool, EpisodeError> {
        match out {
            Out::F16(o) => self.read_rows_direct(path, entry, rows, tokens, o),
            Out::F32(o) => self.read_rows_direct(path, entry, rows, tokens, o),
            Out::F64(o) => self.read_rows_direct(path, entry, rows, tokens, o),
        }
    }

    fn close(&self) {
        H5Tree::close(self)
    }

    fn open_state(&self) -> Option<OpenState> {
        Some(self.state())
    }

    fn stored_steps(&self, path: &str) -> Result<(usize, usize), EpisodeError> {
        self.stored_steps_of(path)
    }

    fn limit_steps(&self, t: usize) {
        self.limit.store(t, std::sync::atomic::Ordering::Relaxed);
        // Shapes and plans looked up before were the datasets' own.
        self.nodes.clear();
        self.plans.clear();
    }

    fn limit_kept(&self, k: usize) {
        self.kept_limit
            .store(k, std::sync::atomic::Ordering::Relaxed);
        self.nodes.clear();
        self.plans.clear();
    }

    fn cut(&self) -> Option<(u64, u64)> {
        H5Tree::cut(self)
    }

    fn read_u8(&self, path: &str, sel: Sel) -> Result<ArrayD<u8>, EpisodeError> {
        let ds = self.dataset(path)?;
        let desc = self.type_of(&ds, path)?;
        match desc {
            TypeDescriptor::Unsigned(IntSize::U1) => self.read_numeric::<u8>(&ds, path, sel),
            other => Err(EpisodeError::invalid(
                &self.path,
                format!("dataset '{path}'"),
                "uint8 pixels",
                format!("{other}"),
            )),
        }
    }

    fn read_strings(&self, path: &str) -> Result<Vec<String>, EpisodeError> {
        let ds = self.dataset(path)?;
        let shape = ds.shape();
        if shape.len() > 1 {
            return Err(EpisodeError::invalid(
                &self.path,
                format!("dataset '{path}'"),
                "a 1-d array of strings",
                format!("shape {shape:?}"),
            ));
        }
        let n = shape.first().copied().unwrap_or(1);
        check_size(&self.path, &format!("reading '{path}'"), &[n], 64)?;
        let desc = self.type_of(&ds, path)?;
        let err = |e: hdf5::Error| h5err(&self.path, format!("reading dataset '{path}'"), e);
        match desc {
            TypeDescriptor::VarLenUnicode | TypeDescriptor::VarLenAscii => {
                var_len_strings(&ds, desc == TypeDescriptor::VarLenUnicode).map_err(err)
            }
            TypeDescriptor::FixedAscii(len) | TypeDescriptor::FixedUnicode(len) => {
                check_size(&self.path, &format!("reading '{path}'"), &[n, len], 1)?;
                fixed_strings(ds.id(), false, len, n).map_err(|message| EpisodeError::Hdf5 {
                    path: self.path.clone(),
                    what: format!("reading dataset '{path}'"),
                    message,
                })
            }
            other => Err(EpisodeError::invalid(
                &self.path,
                format!("dataset '{path}'"),
                "strings",
                format!("{other}"),
            )),
        }
    }
}

/// Decodes a chunk into `d`, the part of the output from the chunk's value `skip` on: straight
/// into `d` where the part starts the chunk, else through a scratch buffer of `skip + d.len()`
/// values (a decoder writes a chunk's first values).
fn decode_part<T: Copy + Default, E>(
    d: &mut [T],
    skip: usize,
    wrap: impl Fn(&mut [T]) -> Out<'_>,
    decode: impl FnOnce(Out) -> Result<(), E>,
) -> Result<(), E> {
    if skip == 0 {
        return decode(wrap(d));
    }
    let mut tmp = vec![T::default(); skip + d.len()];
    let r = decode(wrap(&mut tmp));
    d.copy_from_slice(&tmp[skip..]);
    r
}

#[cfg(test)]
mod tests {
    use super::MemberList;

    #[test]
    fn a_listing_that_repeats_or_runs_on_is_stopped_with_a_message() {
        let mut l = MemberList::new(3);
        assert!(l.add("a").is_ok());
        assert!(l.add("b").is_ok());
        let e = l.add("a").unwrap_err();
        assert!(e.contains("'a' is listed twice"), "{e}");
        assert!(l.add("c").is_ok());
        let e = l.add("d").unwrap_err();
        assert!(e.contains("more than 3 links"), "{e}");
        assert_eq!(l.names.into_iter().collect::<Vec<_>>(), ["a", "b", "c"]);
    }
}
