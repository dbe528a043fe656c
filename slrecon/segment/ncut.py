"""The normalized cut of one foreground (paper Section 2.4, steps 1-5, eq. 2-3): the colours and
the mask on the half-size grid (step 1), the graph of eq. 2 and the eigenvectors of eq. 3
(slrecon.segment.spectral, steps 2-4), k-means seeded with the regional maxima (step 5), over the
whole graph or over each connected component, and the labels back at full resolution.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse.csgraph import connected_components
from slrecon.preprocess import blur, colour_vectors
from slrecon.segment.foreground import Foreground
from slrecon.segment.spectral import kmeans_rows, laplacian_eigenvectors, similarity_graph

__all__ = ["ncut_labels", "MAX_EMBEDDING_BYTES", "MAX_BLOCK_NODES"]

MAX_EMBEDDING_BYTES = 2**29  # (nodes x K) float64 embedding above 512 MiB: ncut falls back to watershed
MAX_BLOCK_NODES = 40000      # ... and so does a graph component this large that needs eigenvectors


def _unit_rows(vecs: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length (zero rows stay zero): ``colour_vectors`` of a finite (n, k)
    embedding, the same values without its full-size masks (the embedding is large: n x K)."""
    norm = np.linalg.norm(vecs, axis=1, keepdims=True)
    norm[norm == 0] = 1.0
    return vecs / norm


def _small_grid(fg: Foreground, *, smooth_sigma: float, ksize: int) -> tuple[np.ndarray, np.ndarray]:
    """Step 1 of the paper: the smoothed colour image and the mask at scale 0.5 (2 x 2 blocks).

    Colours: the crop's channels smoothed (the paper's pre-processing), then averaged over 2 x 2
    blocks (= cv2.resize by 0.5 with INTER_AREA). Mask: a block is in when any of its 4 pixels is,
    so every full-resolution mask pixel has a block to take its label from.
    """
    img = blur(fg.image, smooth_sigma, ksize) if smooth_sigma > 0 else fg.image
    h, w = fg.mask.shape
    ph, pw = h + h % 2, w + w % 2
    pad = np.zeros((ph, pw, img.shape[2]))
    pad[:h, :w] = img
    # 2 x 2 block means by strided sums (equal to reshape-and-mean, bit for bit, 15x faster)
    small = (pad[0::2, 0::2] + pad[0::2, 1::2] + pad[1::2, 0::2] + pad[1::2, 1::2]) / 4.0
    mask = np.zeros((ph, pw), dtype=bool)
    mask[:h, :w] = fg.mask
    return colour_vectors(small), mask[0::2, 0::2] | mask[0::2, 1::2] | mask[1::2, 0::2] | mask[1::2, 1::2]


def ncut_labels(fg: Foreground, *, per_component: bool, smooth_sigma: float, ksize: int, r: float, eps1: float,
                eps2: float) -> np.ndarray | None:
    """Crop labels (h, w) from the normalized cut; None if the graph is too large (caller falls back)."""
    colours, mask_small = _small_grid(fg, smooth_sigma=smooth_sigma, ksize=ksize)
    W, nodes = similarity_graph(colours, mask_small, r=r, eps1=eps1, eps2=eps2)
    ws = mask_small.shape[1]
    node_of = np.full(mask_small.size, -1, dtype=np.int64)
    node_of[nodes] = np.arange(nodes.size)
    seed_node = node_of[(fg.marker_rc[:, 0] // 2) * ws + fg.marker_rc[:, 1] // 2]  # (K,), all >= 0
    k_all = fg.n_maxima
    cluster = np.full(nodes.size, -1, dtype=np.int64)  # marker index 0..K-1 of each node
    n_comp, comp = connected_components(W, directed=False)
    biggest = np.bincount(comp).max()
    if not per_component:
        if nodes.size * k_all * 8 > MAX_EMBEDDING_BYTES or (k_all > n_comp and biggest > MAX_BLOCK_NODES):
            return None
        _, vecs = laplacian_eigenvectors(W, k_all, seeds=seed_node)
        A = _unit_rows(vecs)  # step 4: rows normalised to unit length
        cluster = kmeans_rows(A, A[seed_node])
    else:
        seeds_of = [[] for _ in range(n_comp)]
        for m, node in enumerate(seed_node):
            seeds_of[comp[node]].append(m)
        for c in range(n_comp):
            members = np.flatnonzero(comp == c)
            mk = np.array(seeds_of[c], dtype=np.int64)
            if len(mk) == 1:
                cluster[members] = mk[0]
                continue
            if members.size * len(mk) * 8 > MAX_EMBEDDING_BYTES or members.size > MAX_BLOCK_NODES:
                return None
            pos = np.searchsorted(members, seed_node[mk])
            _, vecs = laplacian_eigenvectors(W[members][:, members], len(mk), seeds=pos)
            A = _unit_rows(vecs)  # rows in the order of ``members``
            cluster[members] = mk[kmeans_rows(A, A[pos])]
    # Labels back at full resolution: each mask pixel takes the label of its 2 x 2 block.
    h, w = fg.mask.shape
    label_small = np.zeros(mask_small.size, dtype=np.int32)
    label_small[nodes] = cluster + 1
    label_small = label_small.reshape(mask_small.shape)
    rr, cc = np.nonzero(fg.mask)
    labels = np.zeros((h, w), dtype=np.int32)
    labels[rr, cc] = label_small[rr // 2, cc // 2]
    return labels
