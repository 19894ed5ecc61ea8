"""Structure from motion through pycolmap's database pipeline.

Stages (each a function, all writing into one COLMAP database):
``scan_photos`` → ``extract`` (SIFT, one camera per (make, model, size, focal prior) group with
the EXIF focal length as prior) → ``match`` (exhaustive | sequential | spatial, ratio test +
geometric verification) → ``map_incremental`` (incremental mapping + bundle adjustment).

Why the defaults differ from pycolmap's: on the Lund street walk (29 iPhone photos, forward
motion, 1024×768) pycolmap's defaults register 12/29 in the largest model. Forward motion gives
small triangulation angles, so the default initial pair (≥ 16° and ≥ 100 inliers) is found only
between far-apart photos with few matches, and with one camera per image and free focal lengths
the models break up. One shared camera per device with the EXIF focal held fixed during
mapping, an initial pair at ≥ 4° with ≥ 50 inliers and registration from ≥ 15 inliers give one
model of 29/29 (see benchmarks/reconstruct.py).
"""
from __future__ import annotations

import hashlib
import logging
import os
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pycolmap
from tqdm import tqdm

from sitelens.errors import FormatError, InputError
from sitelens.io.exif import IMAGE_SUFFIXES, PhotoMeta, read_photo_meta
from sitelens.reconstruct.colmap_log import colmap_progress

if TYPE_CHECKING:
    from sitelens.reconstruct.georegister import EnuOrigin

logger = logging.getLogger(__name__)

MATCHERS = ("auto", "exhaustive", "sequential", "spatial")
MASK_TAG = "_mask"                            # ODM: IMG_0001_mask.png is the mask of IMG_0001.JPG
GPS_SIGMA_H_M = 5.0
GPS_SIGMA_V_M = 10.0
RTK_MIN_SIGMA_M = 0.01                        # an RTK fix is taken as no better than 1 cm
NO_ALTITUDE_SIGMA_M = 1000.0                  # a fix without altitude: held horizontally only


# COLMAP holds these in 32-bit ints; past them pycolmap fails with a TypeError, not a message
MAX_FEATURES = 1_000_000          # per photo (COLMAP's default is 8192)
MAX_IMAGE_SIZE = 65_536           # pixels on the longest side (a 4 GP photo)
MAX_THREADS = 1024


@dataclass(frozen=True)
class SfmOptions:
    """Typed settings of the SfM stages; unknown keys are an error (dataclass)."""

    matcher: str = "auto"
    max_num_features: int = 8192
    max_image_size: int = 3200                # longest side (px) a photo is read at; COLMAP's default
    first_octave: int = -1                    # SIFT's first octave: -1 upsamples 2× (COLMAP's default)
    camera_model: str = "SIMPLE_RADIAL"
    refine_focal: bool | None = None          # None: refine when half or more have no EXIF focal prior
    init_min_tri_angle_deg: float = 4.0
    init_min_num_inliers: int = 50
    init_max_forward_motion: float = 0.95     # COLMAP's; a poor first model is mapped again at 1.0
    abs_pose_min_num_inliers: int = 15
    min_num_matches: int = 15
    exhaustive_max_images: int = 60           # auto: above this, spatial (GPS) or sequential
    sequential_overlap: int = 10
    spatial_max_neighbors: int = 20
    spatial_max_distance_m: float = 150.0
    guided_matching: bool = False
    use_gps_prior: bool | None = None         # None: when ≥ 3 photos carry distinct GPS fixes
    num_threads: int = -1
    seed: int = 0

    def __post_init__(self) -> None:
        if self.matcher not in MATCHERS:
            raise InputError(f"--matcher: expected one of {', '.join(MATCHERS)}, got {self.matcher!r}")
        if not 64 <= self.max_num_features <= MAX_FEATURES:
            raise InputError(f"--max-features: 64 to {MAX_FEATURES} SIFT features per photo, got {self.max_num_features}")
        if not 200 <= self.max_image_size <= MAX_IMAGE_SIZE:
            raise InputError(f"--max-image-size: 200 to {MAX_IMAGE_SIZE} pixels, got {self.max_image_size}")
        if self.num_threads != -1 and not 1 <= self.num_threads <= MAX_THREADS:
            raise InputError(f"--threads: -1 (all cores) or 1 to {MAX_THREADS}, got {self.num_threads}")


@dataclass(frozen=True)
class PhotoScan:
    """Photos found under a folder. files: their paths relative to root (posix); names: what
    each is called in the model (``model_image_name``: the same unless it holds whitespace)."""

    root: Path
    photos: tuple[PhotoMeta, ...]
    names: tuple[str, ...]
    rejected: tuple[tuple[str, str], ...]     # (file, reason): image suffix but unreadable
    ignored: tuple[tuple[str, str], ...]      # (file, reason): not an image file, or hidden
    files: tuple[str, ...]
    masks: tuple[tuple[str, Path], ...] = ()  # (name, mask image): where SIFT looks (black: nowhere)
    sha1: tuple[str, ...] = ()                # of each photo's bytes, as names (copies are left out)
    rejected_sha1: tuple[str | None, ...] = ()  # of each rejected file's bytes (None: unreadable)
    picture_sha1: tuple[str | None, ...] = ()   # of each photo's picture, without metadata (``picture_sha1``)

    @property
    def name_of_file(self) -> dict[str, str]:
        return dict(zip(self.files, self.names))

    @property
    def mask_of(self) -> dict[str, Path]:
        return dict(self.masks)

    def meta(self, name: str) -> PhotoMeta:
        return self.photos[self.names.index(name)]


def model_image_name(rel: str, taken: set[str] | frozenset[str] = frozenset()) -> str:
    """The name a photo gets in the model (COLMAP's image name, images/NAME): its path relative
    to the photo folder with whitespace made "_" (COLMAP's pair lists are split at spaces), "_"
    before a name starting with "#" (a pair list's comment: ``match_pairs``), and "-2", "-3"…
    before the suffix when that name is taken."""
    name = "_".join(rel.split()) if any(c.isspace() for c in rel) else rel
    if name.startswith("#"):
        name = "_" + name
    stem, dot, ext = name.rpartition(".")
    k, out = 2, name
    while out in taken:
        out = f"{stem}-{k}.{ext}" if dot else f"{name}-{k}"
        k += 1
    return out


#: photo formats sitelens does not read, by suffix: said so, not "not an image file"
_UNREAD_PHOTO = {".heic": "an HEIC photo", ".heif": "an HEIF photo", ".dng": "a camera raw file",
                 ".cr2": "a camera raw file", ".cr3": "a camera raw file", ".nef": "a camera raw file",
                 ".arw": "a camera raw file", ".raf": "a camera raw file", ".orf": "a camera raw file"}


def is_unread_photo(path: Path) -> bool:
    """A photo in a format sitelens does not read (HEIC, camera raw): a photo the user gave, so
    counted and listed as not registered, where other files are skipped."""
    return path.suffix.lower() in _UNREAD_PHOTO


def not_an_image_reason(path: Path) -> str:
    """Why a file with a suffix outside IMAGE_SUFFIXES is not read as a photo."""
    kind = _UNREAD_PHOTO.get(path.suffix.lower())
    if kind is not None:
        return f"{kind} ({path.suffix}), which sitelens does not read: convert it to JPEG"
    return f"not an image file (suffix {path.suffix or 'none'})"


def odm_mask_beside(photo: Path) -> Path | None:
    """OpenDroneMap's mask of a photo: ``NAME_mask.EXT`` beside ``NAME.EXT`` (any image suffix,
    in any case: ``.Png`` as well; photos are found so too). The first in name order where
    several are there."""
    want = f"{photo.stem}{MASK_TAG}"
    try:
        found = sorted(q for q in photo.parent.iterdir()
                       if q.stem == want and q.suffix.lower() in IMAGE_SUFFIXES and q.is_file())
    except OSError:
        return None
    return found[0] if found else None


def is_odm_mask(path: Path, stems: set[tuple[Path, str]]) -> bool:
    """Whether ``path`` is ODM's mask (``NAME_mask.EXT``) of a photo among ``stems``
    ((folder, stem) of the photos beside it): then it is no photo itself."""
    return path.stem.endswith(MASK_TAG) and (path.parent, path.stem[:-len(MASK_TAG)]) in stems


def mask_file(photo: Path, key: str, mask_dir: Path | None) -> Path | None:
    """A photo's mask: ``mask_dir/KEY.png`` when a mask folder is given (KEY: the photo's path
    under its folder, as COLMAP and OpenSfM name masks), else ODM's beside it; None without one."""
    mask = Path(mask_dir) / f"{key}.png" if mask_dir is not None else odm_mask_beside(photo)
    return mask if mask is not None and mask.is_file() else None


def check_mask(mask: Path, meta: PhotoMeta) -> Path:
    """mask, when it is a whole image of its photo's size without transparency; InputError
    naming it otherwise (COLMAP would apply a mask of another size unscaled, silently losing
    features, read a truncated one as no mask, and ignore transparency)."""
    from PIL import Image, UnidentifiedImageError
    try:
        with Image.open(mask) as im:
            size = im.size
            im.load()                         # a truncated mask would mask nothing, silently
            see_through = (im.mode in ("RGBA", "LA", "PA") or "transparency" in im.info) and \
                im.convert("RGBA").getchannel("A").getextrema()[0] < 255
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as e:
        raise InputError(f"{mask}: not a readable mask image ({e})") from None
    if see_through:
        raise InputError(f"{mask}: the mask has transparent pixels, which COLMAP reads by their colour, not as "
                         "masked: paint what is masked black")
    if size != (meta.width, meta.height):
        raise InputError(f"{mask}: mask is {size[0]}x{size[1]} px, its photo {meta.path.name} is "
                         f"{meta.width}x{meta.height}")
    return mask


MODEL_FILES = ("report.json", "georef.json", "database.db", "sparse/images.bin")


def is_model_dir(path: Path) -> bool:
    """Whether path is a sitelens model folder (the files ``reconstruct`` writes); False for a
    folder that cannot be searched (Path.exists raises on EACCES there)."""
    try:
        return Path(path).is_dir() and all((Path(path) / n).exists() for n in MODEL_FILES)
    except OSError:
        return False


def _walk(root: Path, skip: dict[Path, str] | None = None) -> tuple[list[Path], list[tuple[str, str]]]:
    """Files under root, sorted, through symlinked folders too (each real folder once), and the
    entries left out with why, as paths relative to root: hidden ones (name starting with "."),
    links to a folder holding root (they would walk out of it), the folders in ``skip`` (folder
    → why: the --masks folder, the --out model), sitelens model folders (their thumbnails are no
    photos), folders that cannot be read, broken links and
    entries that are no regular file (a FIFO, a device)."""
    files, left_out, seen = [], [], set()
    real_root = os.path.realpath(root)
    real_skip = {os.path.realpath(k): why for k, why in (skip or {}).items()}

    def unreadable(e: OSError) -> None:
        rel = Path(e.filename).relative_to(root) if e.filename and Path(e.filename).is_relative_to(root) else e.filename
        left_out.append((f"{Path(rel).as_posix()}/", f"a folder that cannot be read ({e.strerror or e}): not searched"))

    for top, dirs, names in os.walk(root, followlinks=True, onerror=unreadable):
        st = os.stat(top)
        if (st.st_dev, st.st_ino) in seen:     # a link back to a folder walked already
            dirs[:] = []
            continue
        seen.add((st.st_dev, st.st_ino))
        rel = Path(top).relative_to(root)
        keep = []
        for d in sorted(dirs):
            real = os.path.realpath(Path(top) / d)
            if d.startswith("."):
                left_out.append(((rel / d).as_posix() + "/", "hidden (its name starts with '.'): not searched"))
            elif real_root == real or real_root.startswith(real + os.sep):
                left_out.append(((rel / d).as_posix() + "/", "a link to a folder holding the photo folder: "
                                                             "not followed"))
            elif real in real_skip:
                left_out.append(((rel / d).as_posix() + "/", real_skip[real]))
            elif not os.path.exists(Path(top) / d):
                left_out.append(((rel / d).as_posix() + "/", "a broken link"))
            elif is_model_dir(Path(top) / d):   # its thumbs/ and images/ are the old model's photos
                left_out.append(((rel / d).as_posix() + "/", "a sitelens model folder: not searched"))
            else:
                keep.append(d)
        dirs[:] = keep
        for n in names:
            f = Path(top) / n
            if n.startswith("."):
                left_out.append(((rel / n).as_posix(), "hidden (its name starts with '.'): not searched"))
            elif f.is_file():
                files.append(f)
            elif not os.path.exists(f):
                left_out.append(((rel / n).as_posix(), "a broken link"))
            else:
                left_out.append(((rel / n).as_posix(), "not a regular file"))
    return sorted(files), sorted(left_out)


def is_utf8(name: str) -> bool:
    """Whether a file name (as Python decodes the file system's bytes) is valid UTF-8."""
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def shown_name(name: str) -> str:
    """A file name fit to print: bytes that are no UTF-8 shown as \\xNN."""
    return name.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")


def _same_pictures(root: Path, files: list[Path], picture: dict[Path, str | None]) -> dict[str, str]:
    """Of ``files`` (under root; no two of the same bytes), those whose JPEG picture (``picture``:
    ``picture_sha1`` by file) another one's is too (their metadata differs), each → the file kept for it: the
    one with a GPS fix, else with EXIF, else the shortest name (a copy re-geotagged keeps its
    fix, whichever name it has); never one whose name COLMAP cannot take (it is refused)."""
    by_picture: dict[str, list[Path]] = {}
    for p in files:
        if picture.get(p) is not None and is_utf8(p.relative_to(root).as_posix()):
            by_picture.setdefault(picture[p], []).append(p)
    out: dict[str, str] = {}
    for group in by_picture.values():
        if len(group) < 2:
            continue
        ranked = []
        for p in group:
            try:
                m = read_photo_meta(p.absolute())
            except FormatError:               # refused below, with its reason
                continue
            rel = p.relative_to(root).as_posix()
            ranked.append((not m.has_gps, not m.has_exif, len(rel), rel))
        ranked.sort()
        for *_, rel in ranked[1:]:
            out[rel] = ranked[0][-1]
    return out


def scan_photos(root: Path, *, min_photos: int = 2, mask_dir: Path | None = None,
                out_dir: Path | None = None) -> PhotoScan:
    """Every image under root (recursively, so several days' folders may be mixed), with EXIF;
    names are ``model_image_name``s.

    Masks (black: no features there; COLMAP's, OpenSfM's and ODM's convention): ``NAME_mask.EXT``
    beside a photo ``NAME.EXT`` (ODM's), which is then no photo itself, or with ``mask_dir``
    ``mask_dir/FILE.png`` for the photo FILE (its path under root; COLMAP's and OpenSfM's).
    ``out_dir``: the model folder being written, not searched where a link in root leads to it.
    Files that cannot be read, or whose names are not UTF-8, are rejected with the reason.
    Raises InputError when root is missing, is a model folder, or holds fewer than
    ``min_photos`` readable photos, when mask_dir is not a folder or holds no mask of any photo,
    and for a mask that is not an image of its photo's size.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: not a folder of photos")
    try:
        os.listdir(root)
    except OSError as e:
        raise InputError(f"{root}: the photo folder cannot be read ({e.strerror or e})") from None
    if is_model_dir(root):
        raise InputError(f"{root}: a sitelens model folder, not a folder of photos (give the folder its "
                         "photos came from; `sitelens add-photos` adds new ones to it)")
    if mask_dir is not None and not Path(mask_dir).is_dir():
        raise InputError(f"--masks {mask_dir}: not a folder")
    photos, names, rejected, ignored = [], [], [], []
    rejected_sha1: list[str | None] = []
    skip = {Path(mask_dir): "the --masks folder"} if mask_dir is not None else {}
    if out_dir is not None:
        skip[Path(out_dir)] = "the --out model folder (a link to it): not searched"
    candidates, left_out = _walk(root, skip=skip)
    ignored += left_out
    stems = {(x.parent, x.stem) for x in candidates if x.suffix.lower() in IMAGE_SUFFIXES}
    rels = {x.relative_to(root).as_posix() for x in candidates}
    masks_here = mask_dir is not None and os.path.realpath(mask_dir) == os.path.realpath(root)
    digests: list[str] = []
    pictures: list[str | None] = []
    # of byte-identical copies the shortest name is the photo ("IMG_1.JPG", not "IMG_1 (1).JPG")
    digest_of: dict[Path, str] = {}
    picture_of: dict[Path, str | None] = {}  # JPEGs: their picture's sha1, without the metadata
    unreadable: dict[Path, str] = {}         # photo → why it cannot be read (listed below)
    for p in candidates:
        if p.suffix.lower() in IMAGE_SUFFIXES:
            try:
                digest_of[p], picture_of[p] = photo_digests(p)
            except OSError as e:
                unreadable[p] = str(e.strerror or e)
    keeper: dict[str, str] = {}              # sha1 → the file kept with those bytes
    for p in sorted(digest_of, key=lambda q: (len(q.relative_to(root).as_posix()), q.relative_to(root).as_posix())):
        keeper.setdefault(digest_of[p], p.relative_to(root).as_posix())
    same_picture = _same_pictures(root, [p for p in digest_of if keeper[digest_of[p]] == p.relative_to(root).as_posix()],
                                  picture_of)
    for p in candidates:
        rel = p.relative_to(root).as_posix()
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            if is_unread_photo(p) and (p.parent, p.stem) in stems:     # IMG_1.HEIC beside its IMG_1.JPG
                ignored.append((shown_name(rel), f"{not_an_image_reason(p).split(',')[0]}, beside a photo of "
                                                 "its name that is read"))
            elif is_unread_photo(p):          # a photo given: counted, and listed as not registered
                rejected.append((shown_name(rel), not_an_image_reason(p)))
                rejected_sha1.append(None)
            else:
                ignored.append((shown_name(rel), not_an_image_reason(p)))
            continue
        if not is_utf8(rel):
            rejected.append((shown_name(rel), "its name is not valid UTF-8, which COLMAP needs: rename it"))
            rejected_sha1.append(digest_of.get(p))
            continue
        if is_odm_mask(p, stems) or (masks_here and rel.lower().endswith(".png") and rel[:-4] in rels):
            continue                          # a mask, found again below through its photo
        if p in unreadable:
            rejected.append((rel, f"cannot be read ({unreadable[p]})"))
            rejected_sha1.append(None)
            continue
        if rel in same_picture:      # one picture twice: two cameras at one spot, as a byte copy would be
            ignored.append((rel, f"the same picture as {same_picture[rel]}, with other metadata (EXIF)"))
            continue
        try:
            m = read_photo_meta(p.absolute())     # cameras.json names the file whatever the cwd
        except FormatError as e:
            rejected.append((rel, str(e).split(": ", 1)[-1]))
            rejected_sha1.append(digest_of[p])
            logger.warning("%s", e)
            continue
        digest = digest_of[p]
        if keeper[digest] != rel:    # the same photo twice would be two cameras at one spot
            ignored.append((rel, f"a copy of {keeper[digest]} (the same bytes)"))
            continue
        digests.append(digest)
        pictures.append(picture_of.get(p))
        photos.append(m)
        names.append(rel)
    files = list(names)
    # names without whitespace (nor a leading "#") keep theirs; the others take the next free such name
    plain = {n for n in files if not any(c.isspace() for c in n) and not n.startswith("#")}
    taken = set(plain)
    for k, n in enumerate(files):
        if n not in plain:
            names[k] = model_image_name(n, taken)
            taken.add(names[k])
    if ignored:
        logger.warning("%s: %d entries skipped (hidden, copies, unreadable, or not images sitelens reads: %s): %s", root, len(ignored),
                       ", ".join(sorted(IMAGE_SUFFIXES)), ", ".join(n for n, _ in ignored[:5])
                       + (" …" if len(ignored) > 5 else ""))
    if len(photos) < min_photos:
        bad = "; ".join(f"{n}: {r}" for n, r in rejected[:3])
        skipped = (f"; {len(ignored)} other entries skipped (e.g. {ignored[0][0]}: {ignored[0][1]})"
                   if ignored else "")
        raise InputError(f"{root}: structure from motion needs at least {min_photos} readable photos, "
                         f"found {len(photos)}" + (f" ({bad})" if bad else "") + skipped)
    no_exif = [n for n, m in zip(names, photos) if not m.has_exif]
    if no_exif:
        logger.warning("%d photos carry no EXIF (no focal prior, no GPS): %s", len(no_exif), ", ".join(no_exif[:5]))
    masks = []
    copies_of: dict[str, list[str]] = {}     # a photo kept → its copies of other metadata, left out
    for d, k in sorted(same_picture.items()):
        copies_of.setdefault(k, []).append(d)
    for f, n, m in zip(files, names, photos):
        mask = mask_file(m.path, f, mask_dir)
        for d in copies_of.get(f, []) if mask is None else []:   # the picture's mask, whichever copy has it
            mask = mask_file(root / d, d, mask_dir)
            if mask is not None:
                break
        if mask is not None:
            masks.append((n, check_mask(mask, m)))
    if mask_dir is not None and not masks:
        raise InputError(f"--masks {mask_dir}: no mask of any photo (the mask of {files[0]} is "
                         f"{Path(mask_dir) / (files[0] + '.png')})")
    if masks:
        logger.info("%d of %d photos masked", len(masks), len(files))
    return PhotoScan(root, tuple(photos), tuple(names), tuple(rejected), tuple(ignored), tuple(files), tuple(masks),
                     tuple(digests), tuple(rejected_sha1), tuple(pictures))


def picture_sha1(data: bytes) -> str | None:
    """SHA-1 (hex) of a JPEG's picture without its metadata (``data``: the file's bytes): every
    segment but APP0–APP15 (EXIF, XMP, ICC…) and comments, then the image data from the first
    start of scan on, so that a copy with its EXIF edited (re-geotagged, re-dated) is known for
    one. None for bytes that are not a JPEG whose segments can be followed."""
    from sitelens.io.images import jpeg_segments

    h = hashlib.sha1()
    for marker, start, end in jpeg_segments(data):
        if marker == 0xDA:                   # start of scan: the rest is the picture
            h.update(data[start:end])
            return h.hexdigest()
        if not (0xE0 <= marker <= 0xEF or marker == 0xFE):
            h.update(data[start:end])
    return None


def photo_digests(path: Path) -> tuple[str, str | None]:
    """(``file_sha1``, ``picture_sha1`` for a .jpg/.jpeg, else None) of the file, read once."""
    data = Path(path).read_bytes()
    return hashlib.sha1(data).hexdigest(), picture_sha1(data) if Path(path).suffix.lower() in (".jpg", ".jpeg") else None


def file_sha1(path: Path) -> str:
    """SHA-1 of a file's bytes (hex): tells a copy of a photo under another name."""
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def link_masks(scan: PhotoScan, names: list[str], work: Path) -> Path | None:
    """The masks of ``names`` linked as COLMAP reads them (``work/masks/NAME.png``, NAME the
    model name); the folder, or None when none of them is masked. COLMAP skips a photo whose
    mask is missing once a mask folder is given, so the unmasked ones get an all-white mask
    (one file per photo size, linked)."""
    mask_of = scan.mask_of
    if not any(n in mask_of for n in names):
        return None
    root = (Path(work) / "masks").absolute()
    root.mkdir(parents=True, exist_ok=True)
    for n in names:
        dst = root / f"{n}.png"
        dst.parent.mkdir(parents=True, exist_ok=True)
        if dst.exists() or dst.is_symlink():
            dst.unlink()
        if n in mask_of:
            os.symlink(Path(mask_of[n]).resolve(), dst)
            continue
        m = scan.meta(n)
        white = root / f".all-{m.width}x{m.height}.png"
        if not white.exists():
            from PIL import Image
            Image.new("L", (m.width, m.height), 255).save(white)
        os.symlink(os.path.relpath(white, dst.parent), dst)   # relative: the model folder is renamed
    return root


def capture_order(scan: PhotoScan) -> list[str]:
    """Names ordered by capture time (photos without one after, by name)."""
    return sorted(scan.names, key=lambda n: (scan.meta(n).capture_time is None, scan.meta(n).capture_time or "", n))


def device_key(m: PhotoMeta) -> tuple:
    """What photos share one camera (intrinsics) by: make, model, size, focal prior (px) and its source."""
    return (m.make, m.model, m.width, m.height, round(m.focal_px_or_default, 1), m.focal_source)


def _camera_groups(scan: PhotoScan, names: list[str]) -> dict[tuple, list[str]]:
    groups: dict[tuple, list[str]] = defaultdict(list)
    for n in names:
        groups[device_key(scan.meta(n))].append(n)
    return groups


def extract(db_path: Path, image_dir: Path, scan: PhotoScan, names: list[str], opts: SfmOptions,
            prior_origin: EnuOrigin | None = None) -> EnuOrigin | None:
    """SIFT into the database; one pycolmap camera per device group, focal prior from EXIF (pixels).

    GPS pose priors of the photos in ``names`` are rewritten as local ENU metres around
    ``prior_origin`` (default: the median of their fixes), so the mapper's prior-position bundle
    adjustment works in metres; returns the origin used (None when no photo carries GPS).
    Only cameras and priors of these photos are touched (add-photos extracts into a database
    that already holds a model's).
    """
    masks = link_masks(scan, names, Path(db_path).parent)
    with colmap_progress("extract (photos)", kind="extract", total=len(names), work=Path(db_path).parent):
        for (make, model, w, h, f, source), group in _camera_groups(scan, names).items():
            _extract_group(db_path, image_dir, group, opts, make, model, w, h, f, source, masks)
    return set_priors(db_path, scan, names, prior_origin)


def _extract_group(db_path: Path, image_dir: Path, group: list[str], opts: SfmOptions,
                   make: str | None, model: str | None, w: int, h: int, f: float, source: str,
                   masks: Path | None = None) -> None:
    """SIFT of one device group's photos, with one shared camera whose focal is f pixels;
    masks: COLMAP's mask folder (``NAME.png`` per masked photo)."""
    ro = pycolmap.ImageReaderOptions()
    if masks is not None:
        ro.mask_path = str(masks)
    ro.camera_model = opts.camera_model
    extra = {"SIMPLE_RADIAL": ",0", "RADIAL": ",0,0", "SIMPLE_PINHOLE": "", "OPENCV": ",0,0,0,0"}
    if opts.camera_model not in extra:
        raise InputError(f"camera_model: expected one of {', '.join(extra)}, got {opts.camera_model!r}")
    if opts.camera_model == "OPENCV":
        ro.camera_params = f"{f},{f},{w / 2},{h / 2}" + extra["OPENCV"]
    else:
        ro.camera_params = f"{f},{w / 2},{h / 2}" + extra[opts.camera_model]
    eo = pycolmap.FeatureExtractionOptions()
    eo.num_threads = opts.num_threads
    eo.max_image_size = opts.max_image_size
    eo.sift.max_num_features = opts.max_num_features
    eo.sift.first_octave = opts.first_octave
    logger.info("camera %s %s %dx%d f=%.1f px (%s): %d photos", make, model, w, h, f, source, len(group))
    pycolmap.extract_features(db_path, image_dir, image_names=group, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=ro, extraction_options=eo)


def set_priors(db_path: Path, scan: PhotoScan, names: list[str], prior_origin: EnuOrigin | None = None
               ) -> EnuOrigin | None:
    """After extraction of ``names``: their cameras' focal prior flag and their GPS pose priors.

    A focal from EXIF is a prior; the default guess is not. WGS84 GPS priors become local ENU
    metres around ``prior_origin`` (default: the median of their fixes) with the photo's stated
    accuracy as σ, else a consumer-grade one (``gps_sigmas_m``). Returns the origin used.
    """
    db = pycolmap.Database.open(str(db_path))
    origin = prior_origin
    try:
        wanted = set(names)
        mine = {i.image_id: i for i in db.read_all_images() if i.name in wanted}
        # COLMAP wrote a WGS84 prior from its own reading of each photo's EXIF GPS; sitelens'
        # reading (which drops broken or implausible tags) decides: a fix it keeps becomes ENU
        # metres, one it drops becomes no prior (a prior COLMAP read differently would otherwise
        # stay WGS84 beside the ENU ones, and the mapper refuses mixed coordinate systems), and a
        # photo whose GPS only sitelens reads gets a prior of its own
        priors = [p for p in db.read_all_pose_priors() if p.corr_data_id.id in mine]
        with_prior = {p.corr_data_id.id for p in priors}
        for i, img in mine.items():
            if i not in with_prior and scan.meta(img.name).has_gps:
                priors.append(pycolmap.PosePrior(corr_data_id=img.data_id))
        metas = {p.corr_data_id.id: scan.meta(mine[p.corr_data_id.id].name) for p in priors}
        fixed = [p for p in priors if metas[p.corr_data_id.id].has_gps]
        if fixed:
            from sitelens.reconstruct.georegister import origin_from_fixes
            lla = np.array([[m.lat_deg, m.lon_deg, np.nan if m.alt_m is None else m.alt_m]
                            for m in (metas[p.corr_data_id.id] for p in fixed)])
            if origin is None:
                with_alt = lla[np.isfinite(lla[:, 2])]
                origin = origin_from_fixes(with_alt if len(with_alt) else np.column_stack([lla[:, :2], np.zeros(len(lla))]))
            lla[~np.isfinite(lla[:, 2]), 2] = origin.alt_m    # no altitude: at the site's, held loosely
            enu_of = dict(zip((p.corr_data_id.id for p in fixed), origin.to_enu(lla)))
        for p in priors:
            m = metas[p.corr_data_id.id]
            p.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
            if m.has_gps:
                sh, sv = gps_sigmas_m(m)
                if m.alt_m is None:
                    sv = NO_ALTITUDE_SIGMA_M
                p.position = enu_of[p.corr_data_id.id]
                p.position_covariance = np.diag([sh**2, sh**2, sv**2])
            else:
                p.position = np.full(3, np.nan)
            if p.corr_data_id.id in with_prior:
                db.update_pose_prior(p)
            else:
                db.write_pose_prior(p)
        for cam_id in {i.camera_id for i in mine.values()}:
            cam = db.read_camera(cam_id)
            img = next(i for i in mine.values() if i.camera_id == cam_id)
            cam.has_prior_focal_length = scan.meta(img.name).focal_px is not None
            db.update_camera(cam)
    finally:
        db.close()
    return origin


def hold_guessed_focals(db_path: Path, names: set[str] | list[str], hold: bool) -> None:
    """Mark the database cameras of ``names`` (photos without an EXIF focal: 1.2 × the longer
    side, a guess) as having a focal prior (``hold``) or not. COLMAP estimates the focal of a
    camera without a prior from its first photo's 2-D–3-D matches as it registers it, and then
    holds it where focals are not refined: one photo's estimate can be far off (a PNG without
    EXIF among five Lund photos: 147 px where the lens gives ~900). While focals are held the
    guess is taken as the prior (and freed after mapping, ``pipeline._free_guessed_focals``);
    set back to no prior afterwards, as extraction wrote it (extend reads the flag as "had an
    EXIF focal"). Matching is unaffected: it is done by then."""
    if not names:
        return
    db = pycolmap.Database.open(str(db_path))
    try:
        wanted = set(names)
        for cam_id in sorted({i.camera_id for i in db.read_all_images() if i.name in wanted}):
            cam = db.read_camera(cam_id)
            if cam.has_prior_focal_length != hold:
                cam.has_prior_focal_length = hold
                db.update_camera(cam)
    finally:
        db.close()


def database_bytes(n_photos: int, n_pairs: int, max_features: int) -> float:
    """About how large COLMAP's database grows (bytes): keypoints (6 floats) and descriptors
    (128 bytes) of every feature, and matches plus verified matches of every pair (≈ 1000
    each, 8 bytes a match), and 20 MB besides (thumbnails, model, point clouds)."""
    return n_photos * max_features * (6 * 4 + 128) + n_pairs * 2 * 1000 * 8 + 20e6


def gps_sigmas_m(meta: PhotoMeta) -> tuple[float, float]:
    """(horizontal, vertical) σ in metres of a photo's GPS fix: its stated accuracy, vertical the
    stated one or twice the horizontal; without one σ 5 m / 10 m (consumer-grade). Clamped to
    1–50 m (a phone's stated accuracy is optimistic), to ``RTK_MIN_SIGMA_M``–50 m for an RTK
    drone's fixed or float solution (DJI XMP RtkFlag with RtkStdLon/Lat/Hgt)."""
    if meta.gps_accuracy_m is None:
        return GPS_SIGMA_H_M, GPS_SIGMA_V_M
    lo = RTK_MIN_SIGMA_M if meta.gps_rtk in ("fixed", "float") else 1.0
    sh = float(np.clip(meta.gps_accuracy_m, lo, 50.0))
    sv = float(np.clip(meta.gps_accuracy_v_m, lo, 50.0)) if meta.gps_accuracy_v_m is not None else 2.0 * sh
    return sh, sv


def gps_spread_m(scan: PhotoScan) -> float:
    """Largest distance (m, horizontal, approx.) of a GPS fix from the fixes' median; 0 without GPS."""
    ll = np.array([[m.lat_deg, m.lon_deg] for m in scan.photos if m.has_gps])
    if len(ll) < 2:
        return 0.0
    med = np.median(ll, axis=0)
    d = (ll - med) * [111_320.0, 111_320.0 * np.cos(np.radians(med[0]))]
    return float(np.linalg.norm(d, axis=1).max())


def choose_matcher(scan: PhotoScan, opts: SfmOptions) -> str:
    """auto: exhaustive up to ``exhaustive_max_images``, then spatial with GPS, else sequential."""
    if opts.matcher != "auto":
        return opts.matcher
    if len(scan.names) <= opts.exhaustive_max_images:
        return "exhaustive"
    with_gps = sum(m.has_gps for m in scan.photos)
    if with_gps >= 0.8 * len(scan.photos) and gps_spread_m(scan) > 1.0:
        return "spatial"
    return "sequential"


def gps_prior_usable(scan: PhotoScan) -> bool:
    """At least 3 photos with GPS, and the fixes spread over more than 1 m."""
    return sum(m.has_gps for m in scan.photos) >= 3 and gps_spread_m(scan) > 1.0


def sequential_pairs(names: list[str], overlap: int) -> list[tuple[str, str]]:
    """Pairs of a sequence as COLMAP's sequential matcher with ``quadratic_overlap`` makes them:
    each name with the next ``overlap`` names and with those 2^k further on (k < overlap)."""
    steps = sorted(set(range(1, overlap + 1)) | {2 ** k for k in range(overlap)})
    return [(a, names[i + d]) for i, a in enumerate(names) for d in steps if i + d < len(names)]


def no_gps_pairs(scan: PhotoScan, overlap: int) -> list[tuple[str, str]]:
    """Each photo without GPS with the ``overlap`` photos before and after it in capture order
    (the pairs a spatial matcher cannot make for it), each pair once."""
    order = capture_order(scan)
    gps = {n for n, m in zip(scan.names, scan.photos) if m.has_gps}
    pairs = {tuple(sorted((a, order[j]))) for i, a in enumerate(order) if a not in gps
             for j in range(max(0, i - overlap), min(len(order), i + overlap + 1)) if j != i}
    return sorted(pairs)


def match_pairs(db_path: Path, pairs, pair_file: Path,
                matching_options: pycolmap.FeatureMatchingOptions | None = None,
                verification_options: pycolmap.TwoViewGeometryOptions | None = None) -> None:
    """SIFT matching + geometric verification (pycolmap) of the named image pairs (model image
    names) into the database, through a pair list written to pair_file and removed after.

    COLMAP's reader skips a line starting with "#" (a comment): a name starting with "#" is
    written second (``model_image_name`` gives none such; a model of older sitelens may hold
    them); a pair of two such names cannot be written, and is left out with a warning."""
    pairs = [(b, a) if a.startswith("#") else (a, b) for a, b in pairs]
    lost = [(a, b) for a, b in pairs if a.startswith("#")]
    if lost:
        logger.warning("%d pairs of photos whose names both start with '#' cannot be matched (COLMAP's pair "
                       "list takes such a line for a comment): %s", len(lost),
                       ", ".join(f"{a} {b}" for a, b in lost[:3]) + (" …" if len(lost) > 3 else ""))
        pairs = [(a, b) for a, b in pairs if not a.startswith("#")]
    if not pairs:
        return
    pair_file.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    po = pycolmap.ImportedPairingOptions()
    po.match_list_path = str(pair_file)
    try:
        with colmap_progress(f"match ({len(pairs)} pairs)", kind="match", total=-(-len(pairs) // po.block_size),
                             work=pair_file.parent, unit="block"):
            pycolmap.match_image_pairs(db_path, matching_options=matching_options or pycolmap.FeatureMatchingOptions(),
                                       pairing_options=po,
                                       verification_options=verification_options or pycolmap.TwoViewGeometryOptions())
    finally:
        pair_file.unlink()


def matching_options(opts: SfmOptions) -> tuple[pycolmap.FeatureMatchingOptions, pycolmap.TwoViewGeometryOptions]:
    """COLMAP's matching and two-view verification settings for opts (threads, guided matching,
    the RANSAC seed)."""
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = opts.num_threads
    mo.guided_matching = opts.guided_matching
    vo = pycolmap.TwoViewGeometryOptions()
    vo.ransac.random_seed = opts.seed
    return mo, vo


def match(db_path: Path, scan: PhotoScan, opts: SfmOptions) -> str:
    """Match and verify pairs; returns the matcher used."""
    kind = choose_matcher(scan, opts)
    mo, vo = matching_options(opts)
    if kind == "spatial":
        if gps_spread_m(scan) <= 1.0:
            raise InputError(f"{scan.root}: --matcher spatial needs GPS fixes that differ; "
                             "the photos carry none or all share one fix")
        po = pycolmap.SpatialPairingOptions()
        po.max_num_neighbors = opts.spatial_max_neighbors
        po.max_distance = opts.spatial_max_distance_m
        po.ignore_z = True
        with colmap_progress("match (spatial, photos)", kind="match", total=len(scan.names),
                             work=Path(db_path).parent):
            pycolmap.match_spatial(db_path, matching_options=mo, pairing_options=po, verification_options=vo)
        # COLMAP pairs photos by their GPS priors only: one without GPS would get no pair at all;
        # it is paired with its neighbours in capture order instead
        match_pairs(db_path, no_gps_pairs(scan, opts.sequential_overlap), Path(db_path).with_name("pairs-no-gps.txt"),
                    mo, vo)
    elif kind == "sequential":
        # each photo with the next ``overlap`` ones and those 2, 4, 8 … further on, in capture
        # order (COLMAP's sequential matcher goes by name, which for a log of several devices —
        # IMG_…, DSC_… — is not the order they were taken in)
        match_pairs(db_path, sequential_pairs(capture_order(scan), opts.sequential_overlap),
                    Path(db_path).with_name("pairs-sequential.txt"), mo, vo)
    else:
        # COLMAP reports exhaustive matching per block of 50 × 50 photos: a set of up to 50 is one
        # step (smaller blocks would show more, at 20–30 % more matching time)
        n, po = len(scan.names), pycolmap.ExhaustivePairingOptions()
        with colmap_progress(f"match (exhaustive, {n * (n - 1) // 2} pairs)", kind="match",
                             total=(-(-n // po.block_size)) ** 2, work=Path(db_path).parent, unit="block"):
            pycolmap.match_exhaustive(db_path, matching_options=mo, pairing_options=po, verification_options=vo)
    return kind


def mapper_options(opts: SfmOptions, refine_focal: bool, gps_prior: bool = False) -> pycolmap.IncrementalPipelineOptions:
    """Mapper settings; gps_prior: EXIF GPS (pose priors in the database) as a robust position
    prior in bundle adjustment, which keeps a long street walk from bending or breaking."""
    o = pycolmap.IncrementalPipelineOptions()
    o.use_prior_position = gps_prior
    o.use_robust_loss_on_prior_position = True
    o.num_threads = opts.num_threads
    o.random_seed = opts.seed
    o.min_num_matches = opts.min_num_matches
    o.min_model_size = 3
    o.mapper.init_min_tri_angle = opts.init_min_tri_angle_deg
    o.mapper.init_min_num_inliers = opts.init_min_num_inliers
    o.mapper.init_max_forward_motion = opts.init_max_forward_motion
    o.mapper.abs_pose_min_num_inliers = opts.abs_pose_min_num_inliers
    o.ba_refine_focal_length = refine_focal
    o.mapper.abs_pose_refine_focal_length = refine_focal
    return o


def ba_options(refine_focal: bool) -> pycolmap.BundleAdjustmentOptions:
    """sitelens' bundle adjustments outside the mapper (control points, freed focals): focal as
    asked, distortion refined, principal point held, a soft-L1 loss of 1 px on reprojection."""
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = refine_focal
    opts.refine_principal_point = False
    opts.refine_extra_params = True
    opts.print_summary = False
    opts.ceres.loss_function_type = pycolmap.LossFunctionType.SOFT_L1
    opts.ceres.loss_function_scale = 1.0
    return opts


def map_incremental(db_path: Path, image_dir: Path, out_dir: Path, options: pycolmap.IncrementalPipelineOptions,
                    *, n_images: int, input_path: Path | None = None) -> dict[int, pycolmap.Reconstruction]:
    """Incremental mapping; a progress bar counts registered images. Returns pycolmap's models."""
    out_dir.mkdir(parents=True, exist_ok=True)
    bar = tqdm(total=n_images, desc="map (images registered)", unit="img", disable=None, leave=False)
    def _next() -> None:
        bar.update(1)
    try:
        kwargs = {"input_path": str(input_path)} if input_path else {}
        recs = pycolmap.incremental_mapping(db_path, image_dir, out_dir, options, next_image_callback=_next, **kwargs)
    finally:
        bar.close()
    return recs


@dataclass(frozen=True)
class MappingOutcome:
    """The largest model and why each other photo is not in it."""

    reconstruction: pycolmap.Reconstruction | None
    unregistered: tuple[tuple[str, str], ...]
    other_models: tuple[int, ...] = field(default_factory=tuple)   # sizes of the models not kept


def explain_unregistered(db_path: Path, rec: pycolmap.Reconstruction | None, names: list[str],
                         others: list[pycolmap.Reconstruction]) -> list[tuple[str, str]]:
    """A reason for every photo in ``names`` that ``rec`` does not hold."""
    db = pycolmap.Database.open(str(db_path))
    try:
        images = {i.name: i for i in db.read_all_images()}
        id_to_name = {i.image_id: n for n, i in images.items()}
        best = verified_links(db)
        nkp = {i.image_id: db.num_keypoints_for_image(i.image_id) for i in images.values()}
    finally:
        db.close()
    reg = {rec.images[i].name for i in rec.reg_image_ids()} if rec else set()
    other_of = {}
    for r in others:
        for i in r.reg_image_ids():
            other_of[r.images[i].name] = r.num_reg_images()
    out = []
    for n in names:
        if n in reg:
            continue
        img = images.get(n)
        if img is None:
            out.append((n, "not in the database (feature extraction failed)"))
            continue
        if nkp.get(img.image_id, 0) < 50:
            out.append((n, f"too few SIFT features ({nkp.get(img.image_id, 0)}): blank, blurred or tiny image"))
            continue
        links = sorted(best.get(img.image_id, []), reverse=True)
        links_reg = [(k, b) for k, b in links if id_to_name.get(b) in reg]
        if n in other_of:
            if links_reg:      # linked, but the mapper could not join the two models through it
                k, b = links_reg[0]
                out.append((n, f"registered only in a separate model of {other_of[n]} photos (best link to the "
                               f"main model: {k} verified matches with {id_to_name.get(b)}; too few of them triangulated "
                               "there to register it)"))
            else:
                out.append((n, f"registered only in a separate model of {other_of[n]} photos with no verified "
                               "link to the main model"))
            continue
        if not links:
            out.append((n, "no verified matches with any other photo (another place, or too little overlap)"))
        elif not reg:
            why = ("too few to start from" if links[0][0] < 15 else "with too little parallax to triangulate "
                   "(taken from one spot, or walking straight at the scene)")
            out.append((n, f"no model could be started: its best link is {links[0][0]} verified matches with "
                           f"{id_to_name.get(links[0][1])}, {why}"))
        elif not links_reg:
            out.append((n, f"verified matches only with photos that are not registered either "
                           f"(best {links[0][0]} inliers with {id_to_name.get(links[0][1])})"))
        else:
            k, b = links_reg[0]
            out.append((n, f"pose could not be estimated (best link: {k} verified matches with "
                           f"{id_to_name.get(b)}; too few of them triangulated)"))
    return out


def verified_links(db: pycolmap.Database) -> dict[int, list[tuple[int, int]]]:
    """Image id → (verified matches, other image id) for each pair of the open database that has any."""
    pair_ids, inliers = db.read_two_view_geometry_num_inliers()
    links: dict[int, list[tuple[int, int]]] = defaultdict(list)
    for pid, k in zip(pair_ids, inliers):
        a, b = pycolmap.pair_id_to_image_pair(pid)
        links[a].append((k, b))
        links[b].append((k, a))
    return links


def largest_linked_group(db_path: Path, min_inliers: int = 15) -> int:
    """Photos in the largest group joined by verified pairs (≥ min_inliers matches each, COLMAP's
    two-view minimum) of the database at db_path: 2 where only two photos overlap at all."""
    db = pycolmap.Database.open(str(db_path))
    try:
        links = verified_links(db)
    finally:
        db.close()
    seen: set[int] = set()
    best = 0
    for start in links:
        if start in seen:
            continue
        group, todo = {start}, [start]
        while todo:
            for k, b in links[todo.pop()]:
                if k >= min_inliers and b not in group:
                    group.add(b)
                    todo.append(b)
        seen |= group
        best = max(best, len(group))
    return best


def strongly_linked_out(db_path: Path, rec: pycolmap.Reconstruction | None, min_inliers: int) -> list[str]:
    """Photos of the database that ``rec`` does not hold though they share at least min_inliers
    verified matches with one it does (a model started from a poor pair can leave such out)."""
    if rec is None:
        return []
    reg = set(rec.reg_image_ids())
    db = pycolmap.Database.open(str(db_path))
    try:
        names = {i.image_id: i.name for i in db.read_all_images()}
        links = verified_links(db)
    finally:
        db.close()
    return sorted(names[a] for a, lst in links.items()
                  if a not in reg and any(k >= min_inliers and b in reg for k, b in lst))


def keep_largest(db_path: Path, recs: dict[int, pycolmap.Reconstruction], names: list[str]) -> MappingOutcome:
    if not recs:
        return MappingOutcome(None, tuple(explain_unregistered(db_path, None, names, [])))
    order = sorted(recs.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()), reverse=True)
    main, others = order[0], order[1:]
    return MappingOutcome(main, tuple(explain_unregistered(db_path, main, names, others)),
                          tuple(r.num_reg_images() for r in others))


def link_images(scan: PhotoScan, image_dir: Path, names: list[str]) -> None:
    """Symlink the photos into image_dir under their relative names (one root for pycolmap)."""
    for n in names:
        dst = image_dir / n
        dst.parent.mkdir(parents=True, exist_ok=True)
        if dst.exists() or dst.is_symlink():
            dst.unlink()
        os.symlink(scan.meta(n).path.resolve(), dst)
