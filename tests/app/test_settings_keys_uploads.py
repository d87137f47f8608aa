"""Settings, the keys command, roles and the zip checks, without a server."""

from __future__ import annotations

import sqlite3
import zipfile

import pytest

from app import keys_cli, serve
from app.jobs.bark_id_zip import ZipMember, check_bark_id_zip, extract_member
from app.security import Role
from app.settings import Settings
from app.uploads import MAX_FILE_NAME_BYTES, safe_file_name
from indexer.serving.defaults import GV_SIMILARITY_TOLERANCE, QUERY_MAX_SIDE


def test_settings_come_from_barkid_environment_variables(monkeypatch, tmp_path):
    monkeypatch.setenv("BARKID_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("BARKID_CANDIDATES", "50")
    monkeypatch.setenv("BARKID_THRESHOLD", "9.5")
    monkeypatch.setenv("BARKID_GV_ALPHA", "15")
    monkeypatch.setenv("BARKID_GV_RHO", "0.33")
    monkeypatch.setenv("BARKID_QUERY_MAX_SIDE", "1600")
    settings = Settings()
    assert settings.data_dir == tmp_path
    assert settings.candidates == 50 and settings.threshold == 9.5
    assert (settings.gv_alpha, settings.gv_rho) == (15, 0.33)  # the thesis's GV, on request
    assert settings.query_max_side == 1600  # queries detected at the enrolled photos' working size
    assert settings.resolved_database_url == f"sqlite:///{tmp_path.resolve()}/barkid.sqlite"
    assert settings.max_upload_bytes == 20 * 1024 * 1024 and settings.max_pixels == 40_000_000
    with pytest.raises(ValueError):
        Settings(max_pixels=50_000_000)  # above what the decoder is allowed to allocate
    with pytest.raises(ValueError):
        Settings(gv_rho=0.0)  # no neighbour would need to agree
    with pytest.raises(ValueError):
        Settings(query_max_side=32)  # below the smallest photo a signature is made of
    with pytest.raises(ValueError):
        Settings(gv_threads=0)
    assert Settings.model_fields["query_max_side"].default == QUERY_MAX_SIDE


def test_the_similarity_check_is_on_by_default_and_off_on_request(monkeypatch):
    assert Settings().similarity_tolerance == GV_SIMILARITY_TOLERANCE
    monkeypatch.setenv("BARKID_SIMILARITY_TOLERANCE", "0.04")
    assert Settings().similarity_tolerance == 0.04
    monkeypatch.setenv("BARKID_SIMILARITY_TOLERANCE", "off")
    assert Settings().similarity_tolerance is None
    for bad in ("0", "-0.1", "zero"):
        monkeypatch.setenv("BARKID_SIMILARITY_TOLERANCE", bad)
        with pytest.raises(ValueError):
            Settings()


@pytest.mark.parametrize(("variable", "field", "good", "bad"), [
    ("BARKID_QUERY_RESCALE", "query_rescale", "0.5,2", ("1", "4", "0.1", "near")),
    ("BARKID_QUERY_TILTS", "query_tilts", "1.22,1.56", ("1", "0.7", "3", "steep")),
])
def test_the_second_look_at_other_scales_and_tilts_is_off_by_default_and_bounded(monkeypatch, variable, field, good,
                                                                                  bad):
    assert getattr(Settings(), field) == "off"
    monkeypatch.setenv(variable, good)
    assert getattr(Settings(), field) == good
    for value in bad:
        monkeypatch.setenv(variable, value)
        with pytest.raises(ValueError):
            Settings()


def test_roles_are_a_ladder():
    assert Role.identify < Role.enroll < Role.admin
    with pytest.raises(ValueError, match="valid roles"):
        Role.parse("root")


def test_keys_create_prints_the_key_once_and_stores_only_its_hash(tmp_path, capsys):
    assert keys_cli.cli(["create", "--role", "enroll", "--label", "operator", "--data-dir", str(tmp_path)]) == 0
    key = capsys.readouterr().out.strip()
    assert key.startswith("bk_") and len(key) > 40
    assert keys_cli.cli(["list", "--data-dir", str(tmp_path)]) == 0
    listing = capsys.readouterr().out
    assert "enroll" in listing and "operator" in listing and key not in listing
    with sqlite3.connect(tmp_path / "barkid.sqlite") as db:
        stored = db.execute("SELECT key_hash FROM api_keys").fetchall()
    assert len(stored) == 1 and key not in stored[0][0]
    with pytest.raises(SystemExit) as exit_info:
        keys_cli.cli(["create", "--role", "root", "--data-dir", str(tmp_path)])
    assert exit_info.value.code == 2


def test_serve_refuses_a_bad_port(capsys):
    assert serve.cli(["--port", "70000"]) == 2
    assert "--port" in capsys.readouterr().err


def _zip(tmp_path, entries: dict[str, bytes], compression=zipfile.ZIP_STORED):
    path = tmp_path / "upload.zip"
    with zipfile.ZipFile(path, "w", compression) as z:
        for name, data in entries.items():
            z.writestr(name, data)
    return path


def test_zip_in_bark_id_layout_lists_its_photos_and_skips_other_files(tmp_path):
    path = _zip(tmp_path, {"EL-tree-1_frame-1/a.jpg": b"x", "EL-tree-1_frame-1/notes.txt": b"y",
                           "EL-tree-1_frame-1/a_mask.png": b"m",
                           "__MACOSX/EL-tree-1_frame-1/._a.jpg": b"z", "RP-tree-2_frame-3/b.PNG": b"w"})
    members = check_bark_id_zip(path, max_members=10, max_member_bytes=100, max_total_bytes=1000,
                                max_entries=10)
    assert [(m.surface_label, m.file_name) for m in members] == [("EL-tree-1_frame-1", "a.jpg"),
                                                                 ("RP-tree-2_frame-3", "b.PNG")]


@pytest.mark.parametrize("entries, limits, message", [
    ({"../x/a.jpg": b"x"}, {}, "unsafe path"),
    ({"/abs/a.jpg": b"x"}, {}, "unsafe path"),
    ({"s_f/a.jpg": bytes(range(200))}, {}, "larger than"),
    ({"s_f/a.jpg": b"x", "s_f/b.jpg": b"y"}, {"max_members": 1}, "more than 1"),
    ({"s_f/a.jpg": b"\0" * 90_000}, {"max_member_bytes": 100_000, "max_total_bytes": 1_000_000}, "compression"),
    ({"a.jpg": b"x"}, {}, "Bark-Id layout"),
    ({"s_f/readme.txt": b"x"}, {}, "no photos"),
])
def test_unsafe_zips_are_refused_with_the_reason(tmp_path, entries, limits, message):
    path = _zip(tmp_path, entries, zipfile.ZIP_DEFLATED)
    bounds = {"max_members": 10, "max_member_bytes": 100, "max_total_bytes": 1000, "max_entries": 10, **limits}
    with pytest.raises(ValueError, match=message):
        check_bark_id_zip(path, **bounds)


def test_uploaded_file_names_cannot_leave_their_folder():
    assert safe_file_name("../../etc/passwd") == "passwd"
    assert safe_file_name("C:\\x\\..\\photo 1.jpg") == "photo_1.jpg"
    assert safe_file_name("...") == "photo"


def test_long_upload_file_names_are_cut_to_the_byte_cap_and_keep_their_suffix():
    name = safe_file_name("bark é " + "a" * 300 + ".jpeg")
    assert len(name.encode()) == MAX_FILE_NAME_BYTES and name.endswith(".jpeg")
    assert len(safe_file_name("a" * 300 + "." + "b" * 100).encode()) == MAX_FILE_NAME_BYTES


def _zip_limits(settings: Settings, max_members: int = 10) -> dict[str, int]:
    return {"max_members": max_members, "max_member_bytes": settings.max_upload_bytes,
            "max_total_bytes": settings.max_zip_bytes, "max_entries": settings.max_zip_entries}


def test_every_zip_entry_counts_toward_the_entry_limit(tmp_path, monkeypatch):
    monkeypatch.setenv("BARKID_MAX_ZIP_ENTRIES", "5")
    entries = {"s_f/a.jpg": b"x", **{f"s_f/notes-{i}.txt": b"y" for i in range(5)}}
    with pytest.raises(ValueError, match="6 entries; at most 5"):
        check_bark_id_zip(_zip(tmp_path, entries), **_zip_limits(Settings(data_dir=tmp_path)))


def test_zip_content_is_capped_on_the_sum_of_its_entries(tmp_path, monkeypatch):
    monkeypatch.setenv("BARKID_MAX_ZIP_BYTES", "2500")
    monkeypatch.setenv("BARKID_MAX_UPLOAD_BYTES", "1000")
    entries = {f"s_f/{i}.jpg": bytes(range(256)) * 3 for i in range(4)}  # 768 bytes each, 3,072 in all
    with pytest.raises(ValueError, match="uncompressed"):
        check_bark_id_zip(_zip(tmp_path, entries), **_zip_limits(Settings(data_dir=tmp_path)))


def test_zip_whose_members_pass_the_member_ratio_is_refused_on_the_total_ratio(tmp_path):
    # Ten members each compressed about 150:1 (under the per-member check), like ten 19 MB
    # members in a 1 MB zip.
    member = bytes(range(256)) + b"\0" * 19_000
    entries = {f"s_f/{i}.jpg": member[:-i] for i in range(1, 11)}
    path = _zip(tmp_path, entries, zipfile.ZIP_DEFLATED)
    assert all(19_000 / i.compress_size < 200 for i in zipfile.ZipFile(path).infolist())
    with pytest.raises(ValueError, match="compression ratio .* over all entries"):
        check_bark_id_zip(path, **_zip_limits(Settings(data_dir=tmp_path)))


def test_zip_member_that_understates_its_size_is_cut_off_at_the_declared_size(tmp_path):
    path = _zip(tmp_path, {"s_f/a.jpg": b"x" * 5000})
    raw = bytearray(path.read_bytes())
    for signature, offset in ((b"PK\x03\x04", 22), (b"PK\x01\x02", 24)):  # local and central headers
        at = raw.index(signature) + offset
        raw[at:at + 4] = (100).to_bytes(4, "little")  # uncompressed size: 100 instead of 5,000
    path.write_bytes(bytes(raw))
    [member] = check_bark_id_zip(path, max_members=10, max_member_bytes=1000, max_total_bytes=1000, max_entries=10)
    assert member == ZipMember("s_f/a.jpg", "s_f", "a.jpg", size=100)
    target = tmp_path / "a.jpg"
    with pytest.raises(ValueError, match="s_f/a.jpg"):
        extract_member(path, member, target, max_bytes=1000)
    assert target.stat().st_size <= 100


def _refuse_parsing(monkeypatch):
    def parse(*args, **kwargs):
        raise AssertionError("the zip directory was parsed")

    monkeypatch.setattr(zipfile, "ZipFile", parse)


def test_a_zip_declaring_too_many_entries_is_refused_before_its_directory_is_parsed(tmp_path, monkeypatch):
    path = _zip(tmp_path, {f"s_f/{i}.jpg": b"x" for i in range(6)})
    _refuse_parsing(monkeypatch)
    with pytest.raises(ValueError, match="6 entries; at most 5"):
        check_bark_id_zip(path, max_members=10, max_member_bytes=100, max_total_bytes=1000, max_entries=5)


def test_a_zip_whose_end_record_understates_its_entries_is_refused_before_its_directory_is_parsed(
        tmp_path, monkeypatch):
    path = _zip(tmp_path, {f"s_f/{i}.jpg": b"x" for i in range(6)})
    raw = bytearray(path.read_bytes())
    at = raw.rindex(b"PK\x05\x06")
    raw[at + 8:at + 12] = (1).to_bytes(2, "little") * 2  # entries on this disk, and in all: 1 instead of 6
    path.write_bytes(bytes(raw))
    _refuse_parsing(monkeypatch)
    with pytest.raises(ValueError, match="too large for its 1 entries"):
        check_bark_id_zip(path, max_members=10, max_member_bytes=100, max_total_bytes=1000, max_entries=5)
