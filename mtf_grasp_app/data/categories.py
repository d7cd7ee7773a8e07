"""Object classes of the grasp samples: the paper's 7 Cornell classes and where they come from.

MTF-Grasp groups Cornell's 885 images into 7 object classes (wearables 98, tools 187, bottles and
boxes 123, kitchen items 112, bathroom items 72, eatery 107, others 186). No public per-image list
exists, so a sample's class comes from one of two sources:

* a **categories CSV** supplied by the user (:func:`read_categories_csv`)::

      sample_id,category
      pcd0100,tools
      pcd0101,tools

  header exactly ``sample_id,category``; one row per sample; no empty field, no duplicate id;
  names compared without case or surrounding space, and in a file that uses the paper's classes
  every name must be one of them;
* Cornell's **z.txt** (:func:`read_cornell_z_txt`), whose short object descriptions are mapped to
  a class by a keyword table (:func:`classify_description`, :func:`categories_from_z_txt`).

:func:`assign_categories` then gives every record its class and refuses (``ValueError``) when any
sample has none: a sample is never dropped silently.
"""

from __future__ import annotations

import csv
import difflib
import io
import logging
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from mtf_grasp_app.data.samples import SampleFiles
from mtf_grasp_app.errors import DataError

__all__ = [
    "KEYWORD_CLASSES",
    "OTHERS",
    "PAPER_CLASSES",
    "PAPER_CLASS_COUNTS",
    "ZTxtEntry",
    "assign_categories",
    "categories_from_z_txt",
    "class_count_table",
    "classify_description",
    "count_classes",
    "normalise_category",
    "object_ids_from_z_txt",
    "read_categories_csv",
    "read_cornell_z_txt",
    "write_categories_csv",
]

logger = logging.getLogger(__name__)

PAPER_CLASSES: tuple[str, ...] = (
    "wearables",
    "tools",
    "bottles and boxes",
    "kitchen items",
    "bathroom items",
    "eatery",
    "others",
)
#: Images per class in the paper's split of Cornell (same order as PAPER_CLASSES; sum 885).
PAPER_CLASS_COUNTS: tuple[int, ...] = (98, 187, 123, 112, 72, 107, 186)
#: Class of a description that matches no keyword.
OTHERS = "others"

_KEYWORDS: dict[str, tuple[str, ...]] = {
    "wearables": (
        "shoe", "sneaker", "boot", "sandal", "slipper", "heel", "flipflop", "hat", "cap",
        "beanie", "helmet", "glasses", "sunglasses", "eyeglasses", "goggles", "spectacles",
        "glove", "mitten", "sock", "watch", "wristwatch", "bracelet", "necklace", "earring",
        "belt", "scarf", "tie", "headband", "wristband", "headphone", "earphone", "shirt",
        "wallet", "purse",
    ),
    "tools": (
        "stapler", "screwdriver", "scissors", "scissor", "hammer", "wrench", "spanner", "pliers",
        "plier", "saw", "drill", "chisel", "clamp", "screw", "nail", "bolt", "nut", "file",
        "tape", "ruler", "pen", "pencil", "marker", "highlighter", "eraser", "sharpener", "glue",
        "cutter", "flashlight", "torch", "remote", "mouse", "calculator", "punch", "multimeter",
        "tool", "key", "lock", "carabiner", "clip",
    ),
    "bottles and boxes": (
        "bottle", "box", "can", "carton", "jar", "container", "tin", "canister", "package",
        "packet", "pack", "case", "crate", "tub", "jug", "flask", "thermos", "cylinder", "cube",
        "drum", "cartridge",
    ),
    "kitchen items": (
        "mug", "cup", "bowl", "plate", "pan", "pot", "saucepan", "skillet", "wok", "spoon",
        "fork", "knife", "knives", "spatula", "ladle", "whisk", "kettle", "teapot", "glass", "tumbler",
        "colander", "strainer", "grater", "peeler", "opener", "corkscrew", "tongs", "chopstick",
        "dish", "tray", "lid", "saucer", "coaster", "kitchen", "utensil", "rolling",
    ),
    "bathroom items": (
        "soap", "toothbrush", "toothpaste", "brush", "hairbrush", "comb", "razor", "shaver",
        "shampoo", "conditioner", "lotion", "deodorant", "towel", "sponge", "loofah", "floss",
        "tissue", "plunger", "hairdryer", "dryer", "perfume", "lipstick", "cream", "cosmetic",
        "clipper", "tweezer", "tweezers", "bath", "bathroom",
    ),
    "eatery": (
        "apple", "banana", "orange", "lemon", "lime", "pear", "peach", "plum", "apricot",
        "grape", "strawberry", "cherry", "kiwi", "mango", "melon", "avocado", "coconut",
        "pineapple", "fruit", "tomato", "potato", "onion", "garlic", "carrot", "pepper",
        "cucumber", "eggplant", "zucchini", "corn", "vegetable", "egg", "bread", "bagel", "bun",
        "donut", "doughnut", "cookie", "biscuit", "cracker", "chip", "candy", "chocolate",
        "snack", "food", "cheese", "sandwich", "muffin",
    ),
}

#: Lower-case keyword -> class. A description's class is that of its right-most keyword.
KEYWORD_CLASSES: dict[str, str] = {
    word: category for category, words in _KEYWORDS.items() for word in words
}

_CAMEL_BOUNDARY = re.compile(r"(?<=[a-z])(?=[A-Z])")
_NON_ALPHA = re.compile(r"[^a-z]+")
_MIN_SUFFIX_KEYWORD = 4  # shortest keyword recognised at the end of a compound ("waterbottle")


def _tokens(description: str) -> list[str]:
    spaced = _CAMEL_BOUNDARY.sub(" ", description)
    return [t for t in _NON_ALPHA.split(spaced.lower()) if t]


def _keyword_class(token: str) -> str | None:
    candidates = [token]
    if token.endswith("ies"):
        candidates.append(token[:-3] + "y")
    if token.endswith("es"):
        candidates.append(token[:-2])
    if token.endswith("s"):
        candidates.append(token[:-1])
    for candidate in candidates:
        if candidate in KEYWORD_CLASSES:
            return KEYWORD_CLASSES[candidate]
    return None


def classify_description(description: str) -> str:
    """Map a short object description to one of :data:`PAPER_CLASSES`.

    The description is split into lower-case words (spaces, underscores, punctuation and camelCase
    boundaries separate words). Words are looked up from the right, since the head noun of an
    English noun phrase comes last ("bottle cap" is a cap, "soap bar" is soap); plural forms
    ("-s", "-es", "-ies") are reduced. When no word matches, a word ending in a keyword of at least
    4 letters counts ("waterbottle" -> bottle). Otherwise the class is :data:`OTHERS`.
    """
    tokens = _tokens(description)
    for token in reversed(tokens):
        category = _keyword_class(token)
        if category is not None:
            return category
    for token in reversed(tokens):
        for keyword, category in KEYWORD_CLASSES.items():
            if len(keyword) >= _MIN_SUFFIX_KEYWORD and token.endswith(keyword):
                return category
    return OTHERS


@dataclass(frozen=True)
class ZTxtEntry:
    """What Cornell's ``z.txt`` says about one image.

    Attributes
    ----------
    sample_id : str
        ``"pcd0100"`` for image id ``0100``.
    object_id : str
        Object number as written (``"0"`` .. ``"281"``); views of one object share it.
    description : str
        Short object description (may contain spaces).
    background_id : str
        Background image identifier, the line's last field.
    line_number : int
        First line (1-based) that names this image.
    """

    sample_id: str
    object_id: str
    description: str
    background_id: str
    line_number: int


def read_cornell_z_txt(path: Path) -> dict[str, ZTxtEntry]:
    """Read Cornell's ``z.txt``: one line per labelled rectangle, whitespace separated.

    Each line is ``<image id> <object id> <description> <background id>`` (Cornell's README: image
    id 0000-1034, object id 0-281, a short description, the background image to subtract). The
    description may itself contain spaces: the first two fields and the last one are taken, the
    rest is the description. An image's lines repeat once per rectangle; they must agree on the
    object id. The image id may be written with or without leading zeros or a ``pcd`` prefix.

    Returns
    -------
    dict
        ``sample_id -> ZTxtEntry`` in order of first appearance.

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    ValueError
        A line has fewer than 4 fields, a non-integer image or object id, or an image is given two
        object ids (the message names the file and the 1-based line number).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"z.txt not found: {path}")
    entries: dict[str, ZTxtEntry] = {}
    n_conflicting_descriptions = 0
    text = path.read_bytes().decode("utf-8", errors="replace")
    for line_number, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) < 4:
            raise DataError(
                f"{path}:{line_number}: expected '<image id> <object id> <description>"
                f" <background id>', got {len(fields)} field(s)"
            )
        image_token = fields[0].lower().removeprefix("pcd")
        if not image_token.isdigit():
            raise DataError(f"{path}:{line_number}: the image id (field 1) is not a number")
        if not fields[1].isdigit():
            raise DataError(
                f"{path}:{line_number}: the object id (field 2) is not a non-negative integer"
            )
        entry = ZTxtEntry(
            sample_id=f"pcd{int(image_token):04d}",
            object_id=str(int(fields[1])),
            description=" ".join(fields[2:-1]),
            background_id=fields[-1],
            line_number=line_number,
        )
        previous = entries.get(entry.sample_id)
        if previous is None:
            entries[entry.sample_id] = entry
            continue
        if previous.object_id != entry.object_id:
            raise DataError(
                f"{path}:{line_number}: this line gives its image another object id than line"
                f" {previous.line_number} does"
            )
        if previous.description != entry.description:
            n_conflicting_descriptions += 1
    if n_conflicting_descriptions:
        logger.warning(
            "%s: %d line(s) describe their image differently from its first line; the first"
            " description is used",
            path, n_conflicting_descriptions,
        )
    return entries


def object_ids_from_z_txt(path: Path) -> dict[str, str]:
    """``sample_id -> object id`` from Cornell's ``z.txt`` (see :func:`read_cornell_z_txt`)."""
    return {sample_id: entry.object_id for sample_id, entry in read_cornell_z_txt(path).items()}


def categories_from_z_txt(path: Path) -> dict[str, str]:
    """``sample_id -> class`` from the descriptions in ``z.txt`` (:func:`classify_description`)."""
    return {
        sample_id: classify_description(entry.description)
        for sample_id, entry in read_cornell_z_txt(path).items()
    }


def normalise_category(name: str) -> str:
    """A category name as compared and stored: lower case, single spaces, none around.

    ``" Tools "`` and ``"tools"`` are one class; ``"Bottles  and Boxes"`` is ``"bottles and boxes"``.
    """
    return " ".join(name.split()).lower()


def _decode_text(path: Path, what: str) -> str:
    """The file as UTF-8 text (a byte-order mark dropped), or a ValueError naming file and line."""
    raw = path.read_bytes()
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        line = raw[: error.start].count(b"\n") + 1
        raise DataError(
            f"{path}:{line}: {what} is not UTF-8 text (a byte at offset {error.start});"
            " save it as UTF-8"
        ) from None


def read_categories_csv(path: Path, allowed_classes: Iterable[str] | None = None) -> dict[str, str]:
    """Read a categories CSV: header ``sample_id,category``, then one row per sample.

    Surrounding spaces are stripped, blank lines skipped, a UTF-8 byte-order mark accepted; fields
    may be quoted (a category containing a comma must be). Category names are normalised
    (:func:`normalise_category`: ``Tools``, `` tools `` and ``tools`` are one class).

    Which names are known: with ``allowed_classes``, those. Without, a file that names any of
    :data:`PAPER_CLASSES` is read as using the paper's classes, and every other name in it is
    refused (``tool`` beside ``tools`` is a typo, not an eighth class: it would change every
    robot's DDS). A file naming none of them defines its own classes, and any name is accepted.

    Parameters
    ----------
    path : Path
        The CSV file.
    allowed_classes : iterable of str, optional
        When given (e.g. :data:`PAPER_CLASSES`), any other category is an error.

    Returns
    -------
    dict
        ``sample_id -> category`` (normalised) in file order.

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    ValueError
        Not UTF-8 text, wrong header, a row without exactly two fields, an empty field, a
        duplicate sample id or an unknown category (the message names the file and the line).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"categories file not found: {path}")
    rows = _category_rows(path)
    if allowed_classes is not None:
        allowed = {normalise_category(c) for c in allowed_classes}
        scheme = "allowed"
    else:
        paper_line = next((line for line, _, category in rows if category in PAPER_CLASSES), None)
        allowed = set(PAPER_CLASSES) if paper_line is not None else None
        scheme = f"paper (a paper class on line {paper_line})"
    mapping: dict[str, str] = {}
    for line_number, sample_id, category in rows:
        if allowed is not None and category not in allowed:
            # the hint names one of the known classes; the file's own text is never quoted
            close = difflib.get_close_matches(category, sorted(allowed), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            origin = "" if scheme == "allowed" else f" (the file uses the {scheme} classes)"
            raise DataError(
                f"{path}:{line_number}: unknown category (field 2); expected one of"
                f" {', '.join(sorted(allowed))}{origin}{hint}"
            )
        mapping[sample_id] = category
    return mapping


def _category_rows(path: Path) -> list[tuple[int, str, str]]:
    """``(line, sample_id, normalised category)`` of every data row, the syntax checked."""
    text = _decode_text(path, "categories file")
    reader = csv.reader(io.StringIO(text, newline=""))
    rows: list[tuple[int, str, str]] = []
    first_line: dict[str, int] = {}
    header_seen = False
    for row in reader:
        line_number = reader.line_num
        fields = [field.strip() for field in row]
        if not any(fields):
            continue
        if not header_seen:
            if [f.lower() for f in fields] != ["sample_id", "category"]:
                raise DataError(
                    f"{path}:{line_number}: the first line must be the header 'sample_id,category'"
                )
            header_seen = True
            continue
        if len(fields) != 2:
            raise DataError(f"{path}:{line_number}: expected 2 fields 'sample_id,category', got {len(fields)}")
        sample_id, category = fields
        if not sample_id or not category:
            empty = "sample_id" if not sample_id else "category"
            raise DataError(f"{path}:{line_number}: empty {empty}")
        if sample_id in first_line:
            raise DataError(
                f"{path}:{line_number}: duplicate sample_id (first on line {first_line[sample_id]})"
            )
        first_line[sample_id] = line_number
        rows.append((line_number, sample_id, normalise_category(category)))
    if not header_seen:
        raise DataError(f"{path}: empty file, expected a 'sample_id,category' header")
    return rows


def write_categories_csv(path: Path, categories: Mapping[str, str]) -> None:
    """Write ``sample_id -> category`` in the format :func:`read_categories_csv` reads (LF)."""
    with Path(path).open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(["sample_id", "category"])
        for sample_id, category in categories.items():
            writer.writerow([sample_id, category])


def assign_categories(
    records: Sequence[SampleFiles],
    mapping: Mapping[str, str],
    source: Path | str | None = None,
) -> list[str]:
    """Return each record's category, in record order.

    Parameters
    ----------
    records : sequence of SampleFiles
    mapping : mapping
        ``sample_id -> category`` (from :func:`read_categories_csv` or
        :func:`categories_from_z_txt`).
    source : Path or str, optional
        Where ``mapping`` came from, named in the error message.

    Raises
    ------
    ValueError
        Some records have no category; the message gives their count, the first few ids and the
        mapping's source.
    """
    missing = [record.sample_id for record in records if record.sample_id not in mapping]
    if missing:
        shown = ", ".join(missing[:5]) + (", ..." if len(missing) > 5 else "")
        where = f" in {source}" if source is not None else " in the category mapping"
        raise DataError(
            f"{len(missing)} of {len(records)} sample(s) have no category{where}: {shown}"
        )
    return [mapping[record.sample_id] for record in records]


def count_classes(
    categories: Mapping[str, str] | Iterable[str], classes: Sequence[str] = PAPER_CLASSES
) -> dict[str, int]:
    """Samples per class: ``classes`` first (zeros included), then any other class, sorted."""
    values = categories.values() if isinstance(categories, Mapping) else categories
    counts = {name: 0 for name in classes}
    extra: dict[str, int] = {}
    for category in values:
        if category in counts:
            counts[category] += 1
        else:
            extra[category] = extra.get(category, 0) + 1
    counts.update(dict(sorted(extra.items())))
    return counts


def class_count_table(categories: Mapping[str, str] | Iterable[str]) -> str:
    """A small text table: samples per class next to the paper's Cornell counts."""
    counts = count_classes(categories)
    paper = dict(zip(PAPER_CLASSES, PAPER_CLASS_COUNTS, strict=True))
    width = max(len("class"), *(len(name) for name in counts))
    lines = [f"{'class':<{width}}  {'here':>5}  {'paper':>5}"]
    for name, count in counts.items():
        reference = str(paper[name]) if name in paper else "-"
        lines.append(f"{name:<{width}}  {count:>5}  {reference:>5}")
    lines.append(f"{'total':<{width}}  {sum(counts.values()):>5}  {sum(PAPER_CLASS_COUNTS):>5}")
    return "\n".join(lines)
