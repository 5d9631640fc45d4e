"""Compiled inference of LightGBM tree ensembles: the trees as flat arrays, walked by numba.

``Booster.predict`` spends most of its time outside the trees for the small feature vectors we
have (about 45 floats per point). :class:`CompiledForest` reads the model once from
``Booster.dump_model()`` into arrays (feature, threshold, children, missing-value rule per node;
one value per leaf) and evaluates them with a parallel numba kernel over blocks of points, tree
by tree, so a block's rows stay in cache. Trees of depth <= :data:`MAX_COMPLETE_DEPTH` are also
stored as *complete* binary trees (short leaves padded with splits that always go left): every
point then takes exactly ``depth`` steps with implicit child indices ``2 i + 1 + (x > t)``, no
branch to mispredict, and groups of points walk a tree in lockstep. That kernel serves inputs
without NaN when no node treats zero as missing; the general kernel serves the rest.

The complete trees are walked 16 rows at a time with vector gathers (:func:`_walk16`, LLVM's
``llvm.masked.gather``, emitted through a numba intrinsic: LLVM does not vectorise the lockstep
loop by itself): a block of 256 rows is transposed to feature-major float32 (so a row's value of
feature ``f`` is at ``f * 256 + row``), each tree's nodes lie breadth-first in one flat
feature / threshold pair of arrays, and one step of 16 lanes is three gathers (feature, threshold,
value), one float32 compare and ``2 i + 1 + (x > t)``. On CPUs without gathers LLVM splits them
into scalar loads: same results, scalar speed. The comparison is the same ordered float32
``x > t32`` as the scalar kernels' and leaf values are added per lane in tree order in float64,
so the vector kernel's sums are bitwise those of the scalar ones.

Per-point features repeat a lot (normalised vote histograms, n_views, entropy and v_norm take
few distinct values), so :meth:`CompiledForest.raw_score` first finds the distinct rows
(:func:`unique_rows`: a numba hash table over the rows' bits, exact) and walks the trees once per
distinct row, then scatters the scores back; when nearly every row is distinct (neighbourhood
features) it walks all rows directly. The kernels are serial (``parallel=False``) and release
the GIL: workers, not threads inside a kernel, use the cores (safe under Dask worker threads).

The predictions are the same as LightGBM's: thresholds are compared exactly as LightGBM does
(``double(x) <= threshold``; on float32 input this equals ``x <= t32`` with ``t32`` the largest
float32 not above the threshold, which is what the kernel stores), missing values follow each
node's ``missing_type`` / ``default_left``, and trees are summed in LightGBM's order in float64.
Bitwise-equal rows get bitwise-equal scores, so deduplication changes nothing.
:func:`toolkit.bench.cleaning.benchmark` measures both and checks that they agree.

>>> import lightgbm as lgb
>>> rng = np.random.default_rng(0)
>>> X = rng.random((500, 4)).astype(np.float32); y = (X[:, 0] > 0.5).astype(int)
>>> b = lgb.train({"objective": "binary", "verbose": -1, "num_leaves": 7}, lgb.Dataset(X, y), 5)
>>> bool(np.allclose(CompiledForest.from_booster(b).predict(X), b.predict(X), rtol=0, atol=1e-12))
True
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from llvmlite import ir
from numba.core import cgutils, types
from numba.extending import intrinsic

from ..arrays import unique_rows
from ..errors import InputError

_MISSING_NONE, _MISSING_ZERO, _MISSING_NAN = 0, 1, 2
_ZERO_THRESHOLD = 1e-35
_BLOCK = 256
_LANES = 16
MAX_COMPLETE_DEPTH = 10
DEDUP_MAX_SHARE = 0.8  # walk all rows directly when more than this share of them are distinct


def _f32_floor(t: np.ndarray) -> np.ndarray:
    """Largest float32 <= t (elementwise), so that ``x32 <= result`` iff ``double(x32) <= t``."""
    t = np.asarray(t, dtype=np.float64)
    with np.errstate(over="ignore"):
        f = t.astype(np.float32)
    above = f.astype(np.float64) > t
    f[above] = np.nextafter(f[above], np.float32(-np.inf))
    return f


@dataclass(frozen=True)
class CompiledForest:
    """A LightGBM model as arrays (build with :meth:`from_booster`)."""

    feature: np.ndarray       # (nodes,) int32
    threshold: np.ndarray     # (nodes,) float32, see module docstring
    left: np.ndarray          # (nodes,) int32: >= 0 node index, < 0 leaf -(i + 1)
    right: np.ndarray         # (nodes,) int32
    missing: np.ndarray       # (nodes,) int8: 0 none, 1 zero, 2 NaN
    default_left: np.ndarray  # (nodes,) bool
    leaf_value: np.ndarray    # (leaves,) float64
    root: np.ndarray          # (trees,) int32, encoded like left/right
    tree_class: np.ndarray    # (trees,) int32
    num_class: int
    num_features: int
    objective: str
    sigmoid: float
    depth: int = 0                                 # depth of the complete trees (0: none)
    complete_feature: np.ndarray | None = None     # (trees, 2**depth - 1) int32
    complete_threshold: np.ndarray | None = None   # (trees, 2**depth - 1) float32 (+inf pads)
    complete_leaf: np.ndarray | None = None        # (trees, 2**depth) float64

    @classmethod
    def from_booster(cls, booster) -> "CompiledForest":
        model = booster.dump_model()
        objective = str(model.get("objective", "")).split()
        name = objective[0] if objective else ""
        sigmoid = 1.0
        for part in objective[1:]:
            if part.startswith("sigmoid:"):
                sigmoid = float(part.split(":", 1)[1])
        if name not in ("binary", "multiclass", "regression", "multiclassova", ""):
            raise InputError("model", f"objective {name!r} is not supported by the compiled inference",
                             "use a binary, multiclass or regression model")
        if name == "multiclassova":
            raise InputError("model", "multiclassova models are not supported", "train with objective=multiclass")
        k = int(model.get("num_tree_per_iteration", 1))
        feature, threshold, left, right, missing, dleft, leaves, roots, classes = [], [], [], [], [], [], [], [], []
        missing_code = {"None": _MISSING_NONE, "Zero": _MISSING_ZERO, "NaN": _MISSING_NAN}

        def add(node) -> int:
            if "leaf_value" in node or "split_feature" not in node:
                leaves.append(float(node.get("leaf_value", 0.0)))
                return -len(leaves)
            if node.get("decision_type", "<=") != "<=":
                raise InputError("model", "categorical splits are not supported by the compiled inference",
                                 "train without categorical features")
            i = len(feature)
            feature.append(int(node["split_feature"]))
            threshold.append(float(node["threshold"]))
            missing.append(missing_code.get(node.get("missing_type", "None"), _MISSING_NONE))
            dleft.append(bool(node.get("default_left", True)))
            left.append(0)
            right.append(0)
            left[i] = add(node["left_child"])
            right[i] = add(node["right_child"])
            return i

        for t, tree in enumerate(model["tree_info"]):
            roots.append(add(tree["tree_structure"]))
            classes.append(t % k)
        forest = dict(feature=np.asarray(feature, np.int32), threshold=_f32_floor(np.asarray(threshold, np.float64)),
                      left=np.asarray(left, np.int32), right=np.asarray(right, np.int32),
                      missing=np.asarray(missing, np.int8), default_left=np.asarray(dleft, np.bool_),
                      leaf_value=np.asarray(leaves, np.float64), root=np.asarray(roots, np.int32),
                      tree_class=np.asarray(classes, np.int32), num_class=k,
                      num_features=int(model.get("max_feature_idx", -1)) + 1, objective=name, sigmoid=sigmoid)
        forest.update(_complete_trees(forest))
        return cls(**forest)

    @property
    def num_trees(self) -> int:
        return len(self.root)

    def raw_score(self, X: np.ndarray, kernel: str = "auto", dedup: bool = True) -> np.ndarray:
        """(n, num_class) summed leaf values (LightGBM's ``raw_score=True``).

        ``kernel``: "auto", "complete" (complete trees, 16-lane vector gathers), "complete_scalar"
        (complete trees, scalar lockstep) or "general" (any tree, NaN / zero-as-missing rules).
        ``dedup``: walk the trees once per distinct row (see module docstring); same result.
        """
        X = np.ascontiguousarray(X, dtype=np.float32)
        if X.ndim != 2 or X.shape[1] != self.num_features:
            raise InputError("features", f"got {X.shape[1] if X.ndim == 2 else X.shape} feature columns, "
                             f"the model needs {self.num_features}", "compute the features named in the model's sidecar")
        return self._per_distinct_row(X, kernel, dedup, lambda raw: raw)

    def _per_distinct_row(self, X, kernel, dedup, transform):
        if dedup and len(X) > 1:
            first, inverse = unique_rows(X)
            if len(first) <= DEDUP_MAX_SHARE * len(X):
                return transform(self._raw_score(X[first], kernel))[inverse]
        return transform(self._raw_score(X, kernel))

    def _raw_score(self, X: np.ndarray, kernel: str) -> np.ndarray:
        out = np.zeros((X.shape[0], self.num_class), np.float64)
        use_complete = (self.depth > 0 and not (self.missing == _MISSING_ZERO).any()
                        and not np.isnan(X).any())
        if kernel == "general" or (kernel == "auto" and not use_complete):
            _forest_kernel(X, self.feature, self.threshold, self.left, self.right, self.missing, self.default_left,
                           self.leaf_value, self.root, self.tree_class, out)
        elif use_complete and kernel == "complete_scalar":
            _complete_kernel(X, self.complete_feature, self.complete_threshold, self.complete_leaf,
                             self.tree_class, self.depth, out)
        elif use_complete:
            _complete_vector_kernel(X, self.complete_feature, self.complete_threshold, self.complete_leaf,
                                    self.tree_class, self.depth, self.num_class, out)
        else:
            raise InputError("kernel", "the complete-tree kernel cannot serve this model or input",
                             "use kernel='auto' or 'general'")
        return out

    def predict(self, X: np.ndarray, kernel: str = "auto", dedup: bool = True) -> np.ndarray:
        """Like ``Booster.predict``: probability of class 1 (binary), (n, k) probabilities (multiclass)."""
        X = np.ascontiguousarray(X, dtype=np.float32)
        if X.ndim != 2 or X.shape[1] != self.num_features:
            return self.raw_score(X)  # raises the clear error
        return self._per_distinct_row(X, kernel, dedup, self._probabilities)

    def _probabilities(self, raw: np.ndarray) -> np.ndarray:
        if self.objective == "binary":
            return 1.0 / (1.0 + np.exp(-self.sigmoid * raw[:, 0]))
        if self.objective == "multiclass":
            e = np.exp(raw - raw.max(axis=1, keepdims=True))
            return e / e.sum(axis=1, keepdims=True)
        return raw[:, 0] if self.num_class == 1 else raw


def _complete_trees(f: dict) -> dict:
    """The trees as complete binary trees of one depth (empty when a tree is too deep)."""
    left, right = f["left"], f["right"]
    n_trees = len(f["root"])
    depth_of = np.zeros(len(left), np.int32)
    for i in range(len(left) - 1, -1, -1):  # children always come after their parent
        dl = depth_of[left[i]] if left[i] >= 0 else 0
        dr = depth_of[right[i]] if right[i] >= 0 else 0
        depth_of[i] = 1 + max(dl, dr)
    tree_depth = [int(depth_of[r]) if r >= 0 else 0 for r in f["root"]]
    depth = max(tree_depth + [1])
    if depth > MAX_COMPLETE_DEPTH or n_trees == 0 or n_trees * (2 << depth) >= 2**31:
        return {}  # (the vector kernel indexes nodes and leaves with int32)
    inner = (1 << depth) - 1
    feat = np.zeros((n_trees, inner), np.int32)
    thr = np.full((n_trees, inner), np.inf, np.float32)  # x <= inf: padding always goes left
    leaf = np.zeros((n_trees, 1 << depth), np.float64)
    for t in range(n_trees):
        stack = [(int(f["root"][t]), 0, 0)]
        while stack:
            node, pos, d = stack.pop()
            if node < 0:
                # a leaf at depth d covers the 2**(depth - d) complete leaves below pos (all left turns pad)
                first = ((pos + 1) << (depth - d)) - 1 - inner
                leaf[t, first:first + (1 << (depth - d))] = f["leaf_value"][-node - 1]
                continue
            feat[t, pos] = f["feature"][node]
            thr[t, pos] = f["threshold"][node]
            stack.append((int(left[node]), 2 * pos + 1, d + 1))
            stack.append((int(right[node]), 2 * pos + 2, d + 1))
    return {"depth": depth, "complete_feature": feat, "complete_threshold": thr, "complete_leaf": leaf}


@numba.njit(cache=True, nogil=True)
def _complete_kernel(X, feat, thr, leaf, tree_class, depth, out):
    n = X.shape[0]
    n_trees = feat.shape[0]
    inner = feat.shape[1]
    n_blocks = (n + _BLOCK - 1) // _BLOCK
    for b in range(n_blocks):
        start = b * _BLOCK
        stop = min(n, start + _BLOCK)
        pos = np.empty(_LANES, np.int64)
        for t in range(n_trees):
            c = tree_class[t]
            for g in range(start, stop, _LANES):
                m = min(_LANES, stop - g)
                for j in range(m):
                    pos[j] = 0
                for _ in range(depth):
                    for j in range(m):
                        p = pos[j]
                        pos[j] = 2 * p + 1 + np.int64(X[g + j, feat[t, p]] > thr[t, p])
                for j in range(m):
                    out[g + j, c] += leaf[t, pos[j] - inner]


# -- the vector kernel -------------------------------------------------------------------------

_W = 16       # lanes per vector step
_GROUPS = 8   # vectors walked together (interleaved) per call: _GROUPS * _W rows


def _splat(builder, value, vtype):
    v = builder.insert_element(ir.Constant(vtype, None), value, ir.Constant(ir.IntType(32), 0))
    return builder.shuffle_vector(v, v, ir.Constant(ir.VectorType(ir.IntType(32), _W), [0] * _W))


def _gather(builder, data, index, elem, size):
    """``data[index]`` for a vector of int32 indices, as one ``llvm.masked.gather`` (all lanes on)."""
    i64 = ir.IntType(64)
    v64 = ir.VectorType(i64, _W)
    vec = ir.VectorType(elem, _W)
    base = _splat(builder, builder.ptrtoint(data, i64), v64)
    address = builder.add(base, builder.mul(builder.sext(index, v64), ir.Constant(v64, [size] * _W)))
    pointers = builder.inttoptr(address, ir.VectorType(ir.PointerType(elem), _W))
    mask = ir.VectorType(ir.IntType(1), _W)
    suffix = {"i32": "i32", "float": "f32", "double": "f64"}[str(elem)]
    fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vec, [pointers.type, ir.IntType(32), mask, vec]),
                                        f"llvm.masked.gather.v{_W}{suffix}.v{_W}p0")
    return builder.call(fn, [pointers, ir.Constant(ir.IntType(32), size), ir.Constant(mask, [1] * _W),
                             ir.Constant(vec, None)])


@intrinsic
def _walk16(typingctx, acc, feat, thr, leaf, xt, base, leaf_base, x_offset, acc_offset, depth):
    """Walk one complete tree for ``_GROUPS`` x 16 rows: ``acc[acc_offset + j] += leaf[leaf_base + pos_j]``.

    ``pos_j`` starts at the root (0) and takes ``depth`` steps ``2 pos + 1 + (x > thr[base + pos])``
    with ``x = xt[feat[base + pos] * _BLOCK + x_offset + j]``. The groups' steps are interleaved
    (a gather's latency is hidden behind the other groups' work). Indices are int32 (the callers
    check the sizes). Unaligned vector loads/stores of ``acc``; no fast-math: plain ordered
    compares and one float64 add per lane.
    """
    sig = types.void(acc, feat, thr, leaf, xt, base, leaf_base, x_offset, acc_offset, depth)

    def codegen(context, builder, signature, args):
        i32 = ir.IntType(32)
        v32 = ir.VectorType(i32, _W)
        acc_a, feat_a, thr_a, leaf_a, xt_a = [context.make_array(t)(context, builder, v)
                                              for t, v in zip(signature.args[:5], args[:5])]
        base_v, leaf_base_v, x_off_v = (_splat(builder, builder.trunc(a, i32), v32) for a in args[5:8])
        one = ir.Constant(v32, [1] * _W)
        stride = ir.Constant(v32, [_BLOCK] * _W)
        lanes = [builder.add(x_off_v, ir.Constant(v32, list(range(g * _W, (g + 1) * _W)))) for g in range(_GROUPS)]
        # The root is the same node for every lane: its step is two scalar loads and contiguous
        # vector loads of the feature's values (no gathers). depth >= 1 always.
        root = builder.trunc(args[5], i32)
        f0 = builder.load(builder.gep(feat_a.data, [root]))
        t0 = _splat(builder, builder.load(builder.gep(thr_a.data, [root])), ir.VectorType(ir.FloatType(), _W))
        row0 = builder.add(builder.mul(f0, ir.Constant(i32, _BLOCK)), builder.trunc(args[7], i32))
        pos = []
        for g in range(_GROUPS):
            at = builder.gep(xt_a.data, [builder.add(row0, ir.Constant(i32, g * _W))])
            x = builder.load(builder.bitcast(at, ir.PointerType(ir.VectorType(ir.FloatType(), _W))), align=4)
            first = builder.add(one, builder.zext(builder.fcmp_ordered(">", x, t0), v32))
            pos.append(cgutils.alloca_once_value(builder, first))
        with cgutils.for_range(builder, builder.sub(args[9], ir.Constant(args[9].type, 1))):
            for g in range(_GROUPS):
                p = builder.load(pos[g])
                q = builder.add(p, base_v)
                f = _gather(builder, feat_a.data, q, i32, 4)
                t = _gather(builder, thr_a.data, q, ir.FloatType(), 4)
                x = _gather(builder, xt_a.data, builder.add(builder.mul(f, stride), lanes[g]), ir.FloatType(), 4)
                right = builder.zext(builder.fcmp_ordered(">", x, t), v32)
                builder.store(builder.add(builder.add(builder.shl(p, one), one), right), pos[g])
        acc_offset = builder.trunc(args[8], i32)
        for g in range(_GROUPS):
            value = _gather(builder, leaf_a.data, builder.add(builder.load(pos[g]), leaf_base_v), ir.DoubleType(), 8)
            at = builder.add(acc_offset, ir.Constant(i32, g * _W))
            target = builder.bitcast(builder.gep(acc_a.data, [at]), ir.PointerType(ir.VectorType(ir.DoubleType(), _W)))
            builder.store(builder.fadd(builder.load(target, align=8), value), target, align=8)
        return context.get_dummy_value()

    return sig, codegen


@numba.njit(cache=True, nogil=True)
def _complete_vector_kernel(X, feat, thr, leaf, tree_class, depth, num_class, out):
    """The complete trees over blocks of ``_BLOCK`` rows, ``_GROUPS`` x 16 lanes per call (see :func:`_walk16`)."""
    n, d = X.shape
    n_trees, inner = feat.shape
    n_leaves = leaf.shape[1]
    feat_flat = feat.ravel()
    thr_flat = thr.ravel()
    leaf_flat = leaf.ravel()
    xt = np.zeros(d * _BLOCK, np.float32)
    acc = np.zeros(num_class * _BLOCK, np.float64)
    for start in range(0, n, _BLOCK):
        m = min(n, start + _BLOCK) - start
        for k in range(d):
            for j in range(m):
                xt[k * _BLOCK + j] = X[start + j, k]
            for j in range(m, _BLOCK):
                xt[k * _BLOCK + j] = 0.0   # padding rows: walked, never read back
        acc[:] = 0.0
        step = _GROUPS * _W
        lanes = (m + step - 1) // step * step
        for t in range(n_trees):
            c = tree_class[t]
            for g in range(0, lanes, step):
                _walk16(acc, feat_flat, thr_flat, leaf_flat, xt, t * inner, t * n_leaves - inner, g,
                        c * _BLOCK + g, depth)
        for c in range(num_class):
            for j in range(m):
                out[start + j, c] += acc[c * _BLOCK + j]


@numba.njit(cache=True, nogil=True)
def _forest_kernel(X, feature, threshold, left, right, missing, default_left, leaf_value, root, tree_class, out):
    n = X.shape[0]
    n_trees = root.shape[0]
    n_blocks = (n + _BLOCK - 1) // _BLOCK
    for b in range(n_blocks):
        start = b * _BLOCK
        stop = min(n, start + _BLOCK)
        for t in range(n_trees):
            r = root[t]
            c = tree_class[t]
            for i in range(start, stop):
                node = r
                while node >= 0:
                    x = X[i, feature[node]]
                    m = missing[node]
                    if np.isnan(x) and m != 2:
                        x = np.float32(0.0)
                    if (m == 1 and -_ZERO_THRESHOLD <= x <= _ZERO_THRESHOLD) or (m == 2 and np.isnan(x)):
                        node = left[node] if default_left[node] else right[node]
                    elif x <= threshold[node]:
                        node = left[node]
                    else:
                        node = right[node]
                out[i, c] += leaf_value[-node - 1]
