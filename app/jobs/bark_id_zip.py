"""Bark-Id zips of a bulk enrollment (`<tree>_<frame>/<photo>`): checked to be safe to extract
before any member is read (entries, sizes, ratios, paths, links), then streamed out one member at a
time, never past its declared size."""

from __future__ import annotations

import stat
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from app.uploads import human_bytes
from indexer.core.naming import is_photo

# Photos (JPEG, PNG) barely compress: a higher ratio means a zip bomb, not a photo.
MAX_MEMBER_RATIO = 200
MAX_TOTAL_RATIO = 20
# Central-directory bytes per entry: a 46-byte header, a name, a few extra fields (honest entries
# take 100-200). A larger directory is refused before it is parsed, so its size bounds the work.
MAX_DIRECTORY_BYTES_PER_ENTRY = 256
_END_OF_DIRECTORY = b"PK\x05\x06"
_ZIP64_END_OF_DIRECTORY = b"PK\x06\x06"


@dataclass(frozen=True)
class ZipMember:
    """One photo inside a Bark-Id-layout zip: `<surface_id>/<file>` (surface_id = `<tree>_<frame>`)."""

    name: str  # path inside the zip
    surface_label: str  # the folder, e.g. EL-tree-3_frame-1
    file_name: str
    size: int  # uncompressed bytes, as the zip declares them


def zip_directory_size(path: Path) -> tuple[int, int] | None:
    """(entries, central-directory bytes) as the zip's end record declares them, read from its
    last 64 kB without parsing the directory; None when there is no end record."""
    with open(path, "rb") as file:
        file.seek(0, 2)
        length = file.tell()
        file.seek(max(0, length - 65_536 - 22))
        tail = file.read()
        at = tail.rfind(_END_OF_DIRECTORY)
        if at < 0 or int.from_bytes(tail[at + 20:at + 22], "little") != len(tail) - at - 22:
            return None  # no end record, or the signature is inside the zip's comment
        entries = int.from_bytes(tail[at + 10:at + 12], "little")
        size = int.from_bytes(tail[at + 12:at + 16], "little")
        if (entries == 0xFFFF or size == 0xFFFFFFFF) and at >= 20:  # zip64: the locator sits before the record
            offset = int.from_bytes(tail[at - 12:at - 4], "little")
            file.seek(min(offset, length))
            record = file.read(56)
            if len(record) == 56 and record.startswith(_ZIP64_END_OF_DIRECTORY):
                entries = int.from_bytes(record[32:40], "little")
                size = int.from_bytes(record[40:48], "little")
    return entries, size


def check_bark_id_zip(path: Path, *, max_members: int, max_member_bytes: int, max_total_bytes: int,
                      max_entries: int) -> list[ZipMember]:
    """The photos of a Bark-Id-layout zip, after checking it is safe to extract; ValueError otherwise.

    Refused: not a zip, more than `max_entries` entries of any kind (folders and skipped files
    count; the end record's count and directory size are checked before the directory is parsed), encrypted members, links, absolute paths or `..`, photos not exactly one folder deep,
    more than `max_members` photos, a member over `max_member_bytes`, all entries together over
    `max_total_bytes` uncompressed, a compression ratio over `MAX_MEMBER_RATIO` for one member or
    over `MAX_TOTAL_RATIO` for all of them (zip bombs). Non-photo files and `__MACOSX/` are skipped.
    """
    directory = zip_directory_size(path)
    if directory is not None:
        entries, size = directory
        if entries > max_entries:
            raise ValueError(f"zip holds {entries:,} entries; at most {max_entries:,} are accepted")
        if size > MAX_DIRECTORY_BYTES_PER_ENTRY * max(entries, 1):
            raise ValueError(f"zip directory of {human_bytes(size)} is too large for its {entries:,} entries")
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise ValueError(f"not a readable zip file ({exc})") from None
    members: list[ZipMember] = []
    with archive:
        infos = archive.infolist()
        if len(infos) > max_entries:
            raise ValueError(f"zip holds {len(infos):,} entries; at most {max_entries:,} are accepted")
        total = sum(info.file_size for info in infos)
        if total > max_total_bytes:
            raise ValueError(f"zip content is larger than {human_bytes(max_total_bytes)} uncompressed")
        compressed = sum(info.compress_size for info in infos)
        if total > MAX_TOTAL_RATIO * max(compressed, 1):
            raise ValueError(f"zip has a suspicious compression ratio ({total / max(compressed, 1):.0f}:1 "
                             f"over all entries; photos compress less than {MAX_TOTAL_RATIO}:1)")
        for info in infos:
            name = info.filename
            if info.is_dir():
                continue
            parts = PurePosixPath(name.replace("\\", "/")).parts
            if name.startswith(("/", "\\")) or ".." in parts or (parts and ":" in parts[0]):
                raise ValueError(f"zip member {name!r} has an unsafe path")
            mode = info.external_attr >> 16
            if stat.S_ISLNK(mode):
                raise ValueError(f"zip member {name!r} is a link")
            if info.flag_bits & 0x1:
                raise ValueError(f"zip member {name!r} is encrypted")
            if parts and parts[0] == "__MACOSX" or PurePosixPath(name).name.startswith("."):
                continue
            if not is_photo(PurePosixPath(name)):  # masks (<stem>_mask.png) are no photos
                continue
            if len(parts) != 2:
                raise ValueError(
                    f"zip member {name!r} is not in the Bark-Id layout <tree>_<frame>/<photo> (one folder deep)"
                )
            if info.file_size > max_member_bytes:
                raise ValueError(f"zip member {name!r} is larger than {human_bytes(max_member_bytes)}")
            if info.compress_size and info.file_size / info.compress_size > MAX_MEMBER_RATIO:
                raise ValueError(f"zip member {name!r} has a suspicious compression ratio")
            members.append(ZipMember(name=name, surface_label=parts[0], file_name=parts[1], size=info.file_size))
            if len(members) > max_members:
                raise ValueError(f"zip holds more than {max_members} photos")
    if not members:
        raise ValueError("zip holds no photos in the Bark-Id layout <tree>_<frame>/<photo>")
    return members


def extract_member(path: Path, member: ZipMember, target: Path, max_bytes: int) -> None:
    """Stream one checked member out of the zip to `target`: never more than its declared size nor
    `max_bytes`; ValueError when its data is longer, corrupt or fails its CRC."""
    limit = min(member.size, max_bytes)
    written = 0
    try:
        with zipfile.ZipFile(path) as archive, archive.open(member.name) as source, open(target, "wb") as sink:
            while chunk := source.read(min(1024 * 1024, limit - written + 1)):
                written += len(chunk)
                if written > limit:
                    raise ValueError(f"zip member {member.name!r} is larger than its header says")
                sink.write(chunk)
    except (zipfile.BadZipFile, EOFError, zlib.error) as exc:
        raise ValueError(f"zip member {member.name!r} is corrupt ({exc})") from None
