"""The NumPy reference for attnscope's relevancy core: every rule the Rust core has, written
plainly from the papers (Chefer, Gur & Wolf 2021; Abnar & Zuidema 2020), one function per rule,
without regard to how the Rust does it. NumPy only (no torch, no package imports): the Rust
tests load this file by path (tests/reference/relevancy_ref.py, episode_ref.py) with a Python
that has NumPy and h5py and nothing else.

Arrays are float64; attention and gradients of one step are `[L, H, N, N]`, row = query,
layer 0 first. Layer indices may count from the end (-1 = the last).

    chefer        per layer  Abar = fuse_h max(0, G_h * A_h)   (heads: mean, gradnorm, max)
                  R = I;  R <- R + Abar R   for layers start..L-1   (rules 5-6)
    raw           mean_h A_h of one layer
    rollout       heads fused (mean, max, min), + I, rows normalised, J = Ahat_{L-1} ... Ahat_start
    grad-rollout  the rollout of max(0, mean_h(A_h * G_h))
    gradcam       max(0, mean_h(w_h A_h)), w_h = the mean of G_h, one layer
    gradsam       mean over layers and heads of A_lh * max(0, G_lh) (Barkan et al. 2021)
    attcat        sum_l mean_{h,i} A_l[h, i, j] * c_l[j], c_l = the recorder's block gradient x input
    value-norm    ||sum_h alpha_h[i, j] f_h(x_j)|| of one layer, the recorder's [L, N, N] norms
    encoder-decoder (rule 10, eqs 8-9) and bi-modal (rules 10-11) Chefer

`readout_row` is the row the views show: the readout's row of a method's map, its own entry set
to 0. `episode_rows` reads an episode file with h5py, one step at a time.

Steps with fewer tokens than the file lays out (FORMAT.md: `steps/token_mask`) hold zeros in the
rows and columns of the absent tokens. Computed over the whole N x N step, every method here
gives them 0 in the readout row, and Chefer, raw, rollout and grad-rollout leave the other
entries as the step's own tokens alone give them; Grad-CAM does not: its head weights are the
gradient's mean over the map, and the absent zeros scale them, and the row, by (m/N)^2 for m
tokens present (tested). Compute a masked step over its own tokens.
"""

import numpy as np

HEADS = ["mean", "gradnorm", "max"]
FUSIONS = ["mean", "max", "min"]
METHODS = ["chefer", "raw", "rollout", "grad-rollout", "gradcam", "gradsam"]


def layer_index(k, n_layers):
    """A layer index that may count from the end (-1 = last)."""
    return k + n_layers if k < 0 else k


# ---------------------------------------------------------------- head fusion (rule 5)

def chefer_layer(A, G, heads="mean"):
    """Abar of one layer, A and G [H, Nq, Nk]."""
    pos = np.maximum(G * A, 0.0)  # clamp each head before fusing
    if heads == "mean":
        return pos.mean(axis=0)
    if heads == "max":
        return pos.max(axis=0)
    if heads == "gradnorm":
        norms = np.sqrt((G ** 2).sum(axis=(1, 2)))
        if norms.sum() == 0:
            w = np.full(len(norms), 1.0 / len(norms))
        else:
            w = norms / norms.sum()
        return np.einsum("h,hij->ij", w, pos)
    raise ValueError(heads)


# ---------------------------------------------------------------- chefer, rule 6

def chefer(A, G, heads="mean", start=0):
    """R [N, N] of one step."""
    A = np.asarray(A, dtype=np.float64)
    G = np.asarray(G, dtype=np.float64)
    if A.ndim != 4 or A.shape != G.shape or A.shape[-1] != A.shape[-2]:
        raise ValueError(f"expected attn and grad [L, H, N, N] of one shape, got {A.shape} and {G.shape}")
    L, _, N, _ = A.shape
    R = np.eye(N)
    for l in range(layer_index(start, L), L):
        Abar = chefer_layer(A[l], G[l], heads)
        R = R + Abar @ R
    return R


def chefer_row(A, G, i, heads="mean", start=0):
    """Row i of chefer(): e_i^T (I + Abar_{L-1}) ... (I + Abar_K), last layer first."""
    L, _, N, _ = A.shape
    r = np.zeros(N)
    r[i] = 1.0
    for l in reversed(range(layer_index(start, L), L)):
        r = r + r @ chefer_layer(A[l], G[l], heads)
    return r


# ---------------------------------------------------------------- baselines

def raw(A, layer=-1):
    return A[layer].mean(axis=0)


def fuse_heads(A_l, fusion):
    return {"mean": A_l.mean(axis=0), "max": A_l.max(axis=0), "min": A_l.min(axis=0)}[fusion]


def add_identity_and_normalise(M):
    """(M + I) with rows divided by their sums; a zero-sum row becomes an identity row."""
    M = M + np.eye(M.shape[0])
    s = M.sum(axis=1, keepdims=True)
    out = np.divide(M, s, out=np.zeros_like(M), where=s != 0)
    zero = s[:, 0] == 0
    out[zero] = np.eye(M.shape[0])[zero]
    return out


def rollout_of(maps, N, start=0):
    """maps: the per-layer fused N x N maps, layer 0 first. J = Ahat_{L-1} ... Ahat_K."""
    J = np.eye(N)
    for M in maps[layer_index(start, len(maps)):]:
        J = add_identity_and_normalise(M) @ J
    return J


def rollout(A, fusion="mean", start=0):
    return rollout_of([fuse_heads(A[l], fusion) for l in range(A.shape[0])], A.shape[2], start)


def grad_rollout_layer(A_l, G_l):
    return np.maximum((A_l * G_l).mean(axis=0), 0.0)  # clamp after the mean


def grad_rollout(A, G, start=0):
    maps = [grad_rollout_layer(A[l], G[l]) for l in range(A.shape[0])]
    return rollout_of(maps, A.shape[2], start)


def gradcam_layer(A_l, G_l):
    w = G_l.mean(axis=(1, 2))  # one weight per head: the gradient's mean over the map
    return np.maximum((w[:, None, None] * A_l).mean(axis=0), 0.0)


def gradcam(A, G, layer=-1):
    return gradcam_layer(A[layer], G[layer])


def gradsam(A, G):
    """Grad-SAM: the attention weighted by its clamped gradient, averaged over every layer and
    head (N x N; the readout's row is what a view shows)."""
    A = np.asarray(A, dtype=np.float64)
    G = np.asarray(G, dtype=np.float64)
    if A.shape[0] == 0:
        raise ValueError("Grad-SAM needs a layer")
    return (A * np.maximum(G, 0.0)).mean(axis=(0, 1))


# ---------------------------------------------------------------- over the recorder's reductions

def attcat(A, gxi):
    """AttCAT (Qiang et al. 2022) of one step: A [L, H, N, N], gxi [L, N] (each block input's
    gradient x input summed over the features, per token). Signed, one value per token."""
    A = np.asarray(A, dtype=np.float64)
    c = np.asarray(gxi, dtype=np.float64)
    if A.shape[0] == 0:
        raise ValueError("AttCAT needs a layer")
    if c.shape != (A.shape[0], A.shape[-1]):
        raise ValueError(f"gxi must be [L, N] = {(A.shape[0], A.shape[-1])}, not {c.shape}")
    received = A.mean(axis=(1, 2))          # [L, N]: over heads and queries
    return (received * c).sum(axis=0)


def value_norm(norms, i, layer=-1):
    """Row i of the norm-based attention of one layer (norms [L, N, N])."""
    n = np.asarray(norms, dtype=np.float64)
    return n[layer][i].copy()


def self_attn(method, A, G, heads, fusion, start, layer):
    if method == "chefer":
        return chefer(A, G, heads, start)
    if method == "raw":
        return raw(A, layer)
    if method == "rollout":
        return rollout(A, fusion, start)
    if method == "grad-rollout":
        return grad_rollout(A, G, start)
    if method == "gradcam":
        return gradcam(A, G, layer)
    if method == "gradsam":
        return gradsam(A, G)
    raise ValueError(method)


# ---------------------------------------------------------------- encoder-decoder (rule 10, eqs 8-9)

def normalise_residual(R):
    """n(R) = (R - I), each row divided by its sum, + I. A zero-sum row of R - I stays an
    identity row."""
    n = R.shape[0]
    Rh = R - np.eye(n)
    s = Rh.sum(axis=1, keepdims=True)
    Rh = np.divide(Rh, s, out=np.zeros_like(Rh), where=s != 0)
    return Rh + np.eye(n)


def encdec_chefer(enc, dec, cross, genc, gdec, gcross, heads="mean", start=0):
    N = enc.shape[2]
    Q = dec.shape[2]
    R_ee = np.eye(N)
    R_dd = np.eye(Q)
    R_de = np.zeros((Q, N))
    for l in range(enc.shape[0]):
        R_ee = R_ee + chefer_layer(enc[l], genc[l], heads) @ R_ee
    for l in range(layer_index(start, dec.shape[0]), dec.shape[0]):
        Abar = chefer_layer(dec[l], gdec[l], heads)
        R_dd = R_dd + Abar @ R_dd
        R_de = R_de + Abar @ R_de
        C = chefer_layer(cross[l], gcross[l], heads)
        R_de = R_de + normalise_residual(R_dd).T @ C @ normalise_residual(R_ee)
    return R_de


def encdec(method, enc, dec, cross, genc, gdec, gcross, heads, fusion, start, layer):
    """The baselines follow Chefer's DETR code: raw / gradcam on one cross layer, rollouts
    R_dd^T . C_last . R_ee."""
    if method == "chefer":
        return encdec_chefer(enc, dec, cross, genc, gdec, gcross, heads, start)
    if method == "raw":
        return raw(cross, layer)
    if method == "gradcam":
        return gradcam(cross, gcross, layer)
    if method == "gradsam":
        return gradsam(cross, gcross)
    if method == "rollout":
        R_ee = rollout(enc, fusion, 0)
        R_dd = rollout(dec, fusion, start)
        C = fuse_heads(cross[-1], fusion)
    elif method == "grad-rollout":
        R_ee = grad_rollout(enc, genc, 0)
        R_dd = grad_rollout(dec, gdec, start)
        C = grad_rollout_layer(cross[-1], gcross[-1])
    else:
        raise ValueError(method)
    return R_dd.T @ C @ R_ee


# ---------------------------------------------------------------- bi-modal (rules 10-11)

def bimodal(blocks, n_t, n_i, heads="mean"):
    """blocks: a list of ("self_t", A, G), ("self_i", A, G) or ("co", ti, it) with ti / it
    None or (A, G). Returns R_tt, R_ti, R_it, R_ii."""
    R_tt, R_ii = np.eye(n_t), np.eye(n_i)
    R_ti, R_it = np.zeros((n_t, n_i)), np.zeros((n_i, n_t))
    for b in blocks:
        if b[0] == "self_t":
            Abar = chefer_layer(b[1], b[2], heads)
            R_tt, R_ti = R_tt + Abar @ R_tt, R_ti + Abar @ R_ti
        elif b[0] == "self_i":
            Abar = chefer_layer(b[1], b[2], heads)
            R_ii, R_it = R_ii + Abar @ R_ii, R_it + Abar @ R_it
        else:
            _, ti, it = b
            n_tt, n_ii = normalise_residual(R_tt), normalise_residual(R_ii)
            d_ti = d_tt = d_it = d_ii = 0.0
            if ti is not None:
                C = chefer_layer(ti[0], ti[1], heads)
                d_ti = n_tt.T @ C @ n_ii      # rule 10
                d_tt = C @ R_it               # rule 11
            if it is not None:
                C = chefer_layer(it[0], it[1], heads)
                d_it = n_ii.T @ C @ n_tt
                d_ii = C @ R_ti
            R_ti, R_tt, R_it, R_ii = R_ti + d_ti, R_tt + d_tt, R_it + d_it, R_ii + d_ii
    return R_tt, R_ti, R_it, R_ii


# ---------------------------------------------------------------- readout rows

def method_map(method, A, G, heads="mean", fusion="mean", start=0, layer=-1):
    """The N x N map of a single-stream method."""
    return self_attn(method, A, G, heads, fusion, start, layer)


def readout_row(attn, grad, readout, method="chefer", heads="mean", fusion="mean", start=0, layer=-1):
    """The readout's row of `method`'s map of one step, its own entry set to 0."""
    A = np.asarray(attn, dtype=np.float64)
    G = np.asarray(grad, dtype=np.float64)
    if A.ndim != 4 or A.shape != G.shape or A.shape[-1] != A.shape[-2]:
        raise ValueError(f"expected attn and grad [L, H, N, N] of one shape, got {A.shape} and {G.shape}")
    row = method_map(method, A, G, heads, fusion, start, layer)[readout].copy()
    row[readout] = 0.0
    return row


def present_row(attn, grad, readout, present, method="chefer", heads="mean", fusion="mean", start=0, layer=-1):
    """The readout row of a step computed over the tokens it has (`present`, indices into its N),
    put back at their places, 0 at the absent ones (FORMAT.md: steps/token_mask)."""
    A = np.asarray(attn, dtype=np.float64)
    G = np.asarray(grad, dtype=np.float64)
    p = np.asarray(present, dtype=np.int64)
    if readout not in p:
        raise ValueError(f"the readout token {readout} is not among the step's tokens {p.tolist()}")
    own = readout_row(A[:, :, p[:, None], p[None, :]], G[:, :, p[:, None], p[None, :]],
                      int(np.flatnonzero(p == readout)[0]), method, heads, fusion, start, layer)
    row = np.zeros(A.shape[-1])
    row[p] = own
    return row


def episode_rows(path, target="action", readout=None, method="chefer", heads="mean", fusion="mean",
                 start=0, layer=-1):
    """[T, N] readout rows of an HDF5 episode file, read one step at a time (h5py); a step
    with `steps/token_mask` over the tokens it has."""
    import h5py

    with h5py.File(path, "r") as f:
        a = f["steps/attn/self"]
        g = f[f"steps/grad/{target}/self"]
        mask = f["steps/token_mask"][()] if "steps/token_mask" in f else None
        if readout is None:
            readout = int(f["tokens"].attrs.get("readout", a.shape[-1] - 1))
        if mask is None:
            return np.stack([readout_row(a[t], g[t], readout, method, heads, fusion, start, layer)
                             for t in range(a.shape[0])])
        return np.stack([present_row(a[t], g[t], readout, np.flatnonzero(mask[t]), method, heads, fusion,
                                     start, layer) for t in range(a.shape[0])])
