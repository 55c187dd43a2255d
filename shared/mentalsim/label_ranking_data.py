"""Reader for label-ranking data files: the KEBI benchmark data sets of Cheng and Hüllermeier
(``docs/references.md#label-ranking-benchmark-data``, not shipped) and any file in their format.

Format: a header line ``n_samples,n_features,n_labels``, then one line per sample holding
``n_features`` numbers and then ``n_labels`` ranks, ``rank[j]`` the position of label j
(1 = first). Blank lines are ignored.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mentalsim.errors import RankingInputError


@dataclass(frozen=True)
class LabelRankingData:
    """One data set.

    Attributes
    ----------
    name : str
        The file name without suffix.
    X : ndarray of shape (n_samples, n_features)
        Features.
    Y : ndarray of int64 of shape (n_samples, n_labels)
        Rankings, ``Y[s, j]`` the position of label j in sample s, 1 = first.
    """

    name: str
    X: np.ndarray
    Y: np.ndarray


def load_label_ranking(path: str | Path) -> LabelRankingData:
    """Read a label-ranking file.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    data : LabelRankingData

    Raises
    ------
    RankingInputError
        If the file cannot be read or breaks the format; the message names the file and line.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise RankingInputError(f"cannot read label-ranking file {path}: {error}") from None
    numbered = [(number, line) for number, line in enumerate(lines, start=1) if line.strip()]
    if not numbered:
        raise RankingInputError(
            f"{path}: empty file, expected a header n_samples,n_features,n_labels"
        )
    n_samples, n_features, n_labels = _parse_header(path, *numbered[0])
    rows = numbered[1:]
    if len(rows) != n_samples:
        raise RankingInputError(
            f"{path}: the header announces {n_samples} samples but the file holds {len(rows)}"
        )
    width = n_features + n_labels
    values = np.empty((n_samples, width))
    for row, (number, line) in enumerate(rows):
        fields = line.split(",")
        if len(fields) != width:
            raise RankingInputError(
                f"{path}, line {number}: {len(fields)} values, expected {width} "
                f"({n_features} features, then {n_labels} ranks)"
            )
        try:
            values[row] = [float(field) for field in fields]
        except ValueError:
            raise RankingInputError(f"{path}, line {number}: a value is not a number") from None
    bad = ~np.isfinite(values).all(axis=1)
    if bad.any():
        number = rows[int(np.flatnonzero(bad)[0])][0]
        raise RankingInputError(f"{path}, line {number}: NaN or infinity")
    X, Y = values[:, :n_features], values[:, n_features:]
    bad = ~(np.sort(Y, axis=1) == np.arange(1, n_labels + 1)).all(axis=1)
    if bad.any():
        number = rows[int(np.flatnonzero(bad)[0])][0]
        raise RankingInputError(
            f"{path}, line {number}: the last {n_labels} values must be a permutation of "
            f"1..{n_labels} (the rank of each label)"
        )
    return LabelRankingData(name=path.stem, X=X, Y=Y.astype(np.int64))


def _parse_header(path: Path, number: int, line: str) -> tuple[int, int, int]:
    fields = line.split(",")
    try:
        sizes = [int(field) for field in fields]
    except ValueError:
        sizes = []
    if len(sizes) != 3 or sizes[0] < 1 or sizes[1] < 1 or sizes[2] < 2:
        raise RankingInputError(
            f"{path}, line {number}: the header must be n_samples,n_features,n_labels "
            f"(n_samples, n_features >= 1, n_labels >= 2), got {line.strip()!r}"
        )
    return sizes[0], sizes[1], sizes[2]
