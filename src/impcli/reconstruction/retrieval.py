"""Image retrieval from the local features themselves: VLAD on a vocabulary built on the collection.

VLAD (Jegou et al. 2010): assign each descriptor to its nearest visual word, sum the residuals
(descriptor - word) per word, then power-normalise (signed square root, which damps bursty
repeated structures) and L2-normalise. Two images are then compared by the cosine of their
vectors. The vocabulary is a k-means of a sample of the collection's own descriptors, so
nothing is downloaded and any descriptor type works (RootSIFT, SuperPoint, ALIKED).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from ..errors import ImpError

#: Visual words of the vocabulary; VLAD works with few (its residuals carry the detail).
DEFAULT_WORDS = 64
#: Descriptors sampled from the collection to fit the vocabulary.
DEFAULT_SAMPLE = 100_000


def build_vocabulary(descriptor_sets: Sequence[np.ndarray], words: int = DEFAULT_WORDS,
                     sample: int = DEFAULT_SAMPLE, seed: int = 0) -> np.ndarray:
    """k-means centres (words, D) of up to `sample` descriptors drawn evenly from the sets.

    Fewer descriptors than words shrink the vocabulary to what there is.
    """
    sets = [np.asarray(d, np.float32) for d in descriptor_sets if len(d)]
    if not sets:
        raise ImpError("no descriptors to build a retrieval vocabulary from")
    rng = np.random.default_rng(seed)
    per_set = max(1, sample // len(sets))
    drawn = np.concatenate([d[rng.choice(len(d), min(per_set, len(d)), replace=False)] for d in sets])
    k = int(min(words, len(drawn)))
    if k < 1:
        raise ImpError("no descriptors to build a retrieval vocabulary from")
    cv2.setRNGSeed(seed)  # cv2.kmeans draws its k-means++ seeds from OpenCV's generator
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-4)
    _, _, centres = cv2.kmeans(drawn, k, None, criteria, 1, cv2.KMEANS_PP_CENTERS)
    return centres.astype(np.float32)


def vlad(descriptors: np.ndarray, vocabulary: np.ndarray) -> np.ndarray:
    """The VLAD vector (words * D,) of one image: residual sums, power- then L2-normalised.

    An image without descriptors gets the zero vector (similar to nothing).
    """
    words, dim = vocabulary.shape
    out = np.zeros((words, dim), np.float64)
    descriptors = np.asarray(descriptors, np.float64).reshape(-1, dim)
    if len(descriptors):
        # Squared distances via |a|^2 - 2ab + |b|^2: one matrix product instead of a loop.
        d2 = (descriptors**2).sum(1)[:, None] - 2 * descriptors @ vocabulary.T + (vocabulary.astype(np.float64)**2).sum(1)
        nearest = np.argmin(d2, axis=1)
        np.add.at(out, nearest, descriptors - vocabulary[nearest])
    flat = out.ravel()
    flat = np.sign(flat) * np.sqrt(np.abs(flat))
    norm = np.linalg.norm(flat)
    return (flat / norm if norm > 0 else flat).astype(np.float32)


def global_descriptors(descriptors: Mapping[str, np.ndarray], words: int = DEFAULT_WORDS,
                       seed: int = 0) -> dict[str, np.ndarray]:
    """A unit VLAD vector per image, with a vocabulary fitted on these images."""
    vocabulary = build_vocabulary(list(descriptors.values()), words=words, seed=seed)
    return {name: vlad(d, vocabulary) for name, d in descriptors.items()}


def most_similar(vectors: Mapping[str, np.ndarray], k: int) -> dict[str, list[str]]:
    """For each image the k others with the highest cosine similarity, best first."""
    if k < 1:
        raise ImpError(f"retrieval needs k >= 1, got {k}")
    names = list(vectors)
    if not names:
        return {}
    G = np.stack([np.asarray(vectors[n], np.float64) for n in names])
    similarity = G @ G.T  # the vectors are unit (or zero), so this is the cosine
    np.fill_diagonal(similarity, -np.inf)
    k = min(k, len(names) - 1)
    # Stable sort on the negated scores: ties go to the earlier name, reproducibly.
    order = np.argsort(-similarity, axis=1, kind="stable")[:, :k]
    return {name: [names[j] for j in order[i]] for i, name in enumerate(names)}
