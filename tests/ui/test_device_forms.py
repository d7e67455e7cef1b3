"""The history browser's new pages over HTTP: device create and edit, the audit log, the
selection table of an ``auto`` fit, and the stability table's digits."""

from __future__ import annotations

import re
from html.parser import HTMLParser
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.core.inputs import MAX_DB_INT
from app.core.pagination import encode_cursor
from app.numerics.plate import Plate
from app.numerics.simulate import SimulatedDevice, simulate_plate
from app.ui import forms
from app.ui.service import ratio_digits, stability_table, threshold_digits
from tests.conftest import ADMIN, Keys, make_device, simulated, unique_id, upload
from tests.ui.conftest import Browsers, csrf_of


def api(client: TestClient, path: str, **params: Any) -> Any:
    r = client.get(path, headers=ADMIN, params=params)
    assert r.status_code == 200, r.text
    return r.json()


def errors_of(html: str) -> dict[str, str]:
    """The field errors a form page shows, by input id."""
    return dict(re.findall(r'<p class="field-error" id="err-([\w.]+)">([^<]*)</p>', html))


# ----------------------------------------------------------------------------- create


def test_admin_creates_a_device_with_a_profile(browsers: Browsers, client: TestClient) -> None:
    page = browsers.admin.get("/ui/new-device")
    assert page.status_code == 200
    for f in forms.PROFILE_FIELDS:  # one input per profile field
        assert f'id="{f.name}" name="{f.name}"' in page.text, f.name
    device = unique_id()
    r = browsers.admin.post(
        "/ui/new-device",
        data={
            "csrf_token": csrf_of(page.text),
            "id": device,
            "name": "Film scanner B",
            "unit": "counts",
            "description": "hall B",
            "preset": "scanner",
            "degree": "4",
            "max_s_r_um": "2.5",
            "auto_activate": "no",
            "method": "",
        },
    )
    assert r.status_code == 303, r.text
    assert r.headers["location"] == f"/ui/devices/{device}?saved=created"
    got = api(client, f"/v1/devices/{device}")
    assert (got["name"], got["unit"], got["description"]) == ("Film scanner B", "counts", "hall B")
    assert got["profile"] == {
        "preset": "scanner",
        "degree": 4,
        "max_s_r_um": 2.5,
        "auto_activate": False,
    }
    assert got["resolved_params"]["method"] == "poly"  # the preset's
    assert "Device " + device + " created." in browsers.admin.get(r.headers["location"]).text


def test_bad_device_form_names_every_field_and_keeps_the_values(
    browsers: Browsers, client: TestClient
) -> None:
    page = browsers.admin.get("/ui/new-device")
    r = browsers.admin.post(
        "/ui/new-device",
        data={
            "csrf_token": csrf_of(page.text),
            "id": "Bad Id",
            "name": "kept name",
            "unit": "",
            "degree": "four",
            "stability_p": "0.2",
            "max_age_days": "inf",
        },
    )
    assert r.status_code == 422
    errors = errors_of(r.text)
    assert errors["degree"] == "degree must be an integer, got &#39;four&#39;"
    assert errors["max_age_days"] == "max_age_days must be a finite number, got &#39;inf&#39;"
    assert errors["id"].startswith("id: String should match pattern")
    assert errors["unit"].startswith("unit: String should have at least 1 character")
    assert set(errors) == {"degree", "max_age_days", "id", "unit"}
    assert 'value="kept name"' in r.text and 'value="four"' in r.text
    assert 'value="0.2"' in r.text
    assert 'id="degree" name="degree"' in r.text and 'aria-invalid="true"' in r.text
    assert client.get("/v1/devices/Bad Id", headers=ADMIN).status_code == 404


def test_profile_rules_of_the_api_show_on_the_field(browsers: Browsers) -> None:
    page = browsers.admin.get("/ui/new-device")
    data = {"csrf_token": csrf_of(page.text), "id": unique_id(), "name": "n", "unit": "mm"}
    r = browsers.admin.post("/ui/new-device", data={**data, "degree": "9"})
    assert r.status_code == 422
    assert errors_of(r.text) == {"degree": "degree must be between 1 and 7, got 9"}
    r = browsers.admin.post(
        "/ui/new-device",
        data={**data, "method": "combined", "residual_interpolant": "spline", "residual_step": "2"},
    )
    assert r.status_code == 422
    assert list(errors_of(r.text)) == ["residual_step"]


def test_a_taken_id_is_an_error_on_the_id(browsers: Browsers, client: TestClient) -> None:
    device = make_device(client)
    page = browsers.admin.get("/ui/new-device")
    r = browsers.admin.post(
        "/ui/new-device",
        data={"csrf_token": csrf_of(page.text), "id": device, "name": "again", "unit": "mm"},
    )
    assert r.status_code == 422
    assert errors_of(r.text) == {"id": f"a device with id &#39;{device}&#39; already exists"}


def test_only_admins_create_and_edit_and_csrf_is_checked(
    browsers: Browsers, client: TestClient
) -> None:
    device = make_device(client)
    for web in (browsers.reader, browsers.operator):
        assert web.get("/ui/new-device").status_code == 403
        assert web.get(f"/ui/devices/{device}/edit").status_code == 403
        page = web.get("/ui")
        r = web.post("/ui/new-device", data={"csrf_token": csrf_of(page.text), "id": "x"})
        assert r.status_code == 403 and "needs the admin role" in r.text
    assert browsers.admin.post("/ui/new-device", data={"id": unique_id()}).status_code == 403
    r = browsers.admin.post(f"/ui/devices/{device}/edit", data={"name": "forged"})
    assert r.status_code == 403
    assert api(client, f"/v1/devices/{device}")["name"] == "test device"
    assert "/ui/new-device" not in browsers.reader.get("/ui").text
    assert "/ui/new-device" in browsers.admin.get("/ui").text


# ----------------------------------------------------------------------------- edit


def test_admin_edits_the_profile_and_the_audit_log_shows_it(
    browsers: Browsers, client: TestClient
) -> None:
    device = make_device(client, {"preset": "scanner", "max_s_r_um": 3})
    page = browsers.admin.get(f"/ui/devices/{device}/edit")
    assert page.status_code == 200
    assert '<option value="scanner" selected>' in page.text
    assert 'id="max_s_r_um" name="max_s_r_um" type="text" inputmode="decimal"' in page.text
    assert 'value="3"' in page.text
    form = {
        "csrf_token": csrf_of(page.text),
        "name": "test device",
        "description": "",
        "preset": "scanner",
        "max_s_r_um": "3",
    }
    r = browsers.admin.post(f"/ui/devices/{device}/edit", data=form)
    assert r.status_code == 303 and r.headers["location"].endswith("?saved=unchanged")
    before = len(api(client, f"/v1/devices/{device}/audit")["items"])
    r = browsers.admin.post(
        f"/ui/devices/{device}/edit",
        data={**form, "name": "renamed", "max_s_r_um": "", "degree": "3"},
    )
    assert r.status_code == 303 and r.headers["location"].endswith("?saved=saved")
    got = api(client, f"/v1/devices/{device}")
    assert got["name"] == "renamed"
    assert got["profile"] == {"preset": "scanner", "degree": 3}
    events = api(client, f"/v1/devices/{device}/audit")["items"]
    assert len(events) == before + 1 and events[0]["action"] == "device.profile"
    assert events[0]["actor"] == "key_env_admin"
    log = browsers.reader.get(f"/ui/devices/{device}/audit")
    assert log.status_code == 200
    row = re.search(r'<tr data-action="device.profile">.*?</tr>', log.text, re.S)
    assert row, log.text
    text = row.group(0)
    assert "profile changed" in text
    assert "name: test device → renamed" in text
    assert "profile.degree: — → 3" in text and "profile.max_s_r_um: 3 → —" in text
    assert '<td class="actor"><code>key_env_admin</code></td>' in text  # a reader: by id
    admin_log = browsers.admin.get(f"/ui/devices/{device}/audit").text
    assert 'title="key key_env_admin">CALIB_ADMIN_KEY</span>' in admin_log


def test_a_bad_edit_rerenders_with_the_error_and_changes_nothing(
    browsers: Browsers, client: TestClient
) -> None:
    device = make_device(client, {"preset": "scanner"})
    page = browsers.admin.get(f"/ui/devices/{device}/edit")
    r = browsers.admin.post(
        f"/ui/devices/{device}/edit",
        data={"csrf_token": csrf_of(page.text), "name": "", "stability_p": "0.7"},
    )
    assert r.status_code == 422
    errors = errors_of(r.text)
    assert errors["stability_p"] == "stability_p must be a number in (0, 0.5), got 0.7"
    assert errors["name"].startswith("name: String should have at least 1 character")
    assert 'value="0.7"' in r.text
    assert api(client, f"/v1/devices/{device}")["profile"] == {"preset": "scanner"}


class FormValues(HTMLParser):
    """The values a browser submits from a page's form: inputs, textareas and the
    selected option of each select."""

    def __init__(self) -> None:
        super().__init__()
        self.values: dict[str, str] = {}
        self._textarea: str | None = None
        self._select: str | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = {k: v or "" for k, v in attrs}
        if tag == "input" and "name" in a:
            self.values[a["name"]] = a.get("value", "")
        elif tag == "textarea":
            self._textarea = a["name"]
            self.values[a["name"]] = ""
        elif tag == "select":
            self._select = a["name"]
        elif tag == "option" and self._select and "selected" in a:
            self.values[self._select] = a["value"]

    def handle_endtag(self, tag: str) -> None:
        if tag == "textarea":
            self._textarea = None
        elif tag == "select":
            self._select = None

    def handle_data(self, data: str) -> None:
        if self._textarea:
            self.values[self._textarea] += data


def form_values(html: str) -> dict[str, str]:
    parser = FormValues()
    parser.feed(html)
    return parser.values


def test_saving_the_edit_form_untouched_changes_nothing_and_writes_no_audit_event(
    browsers: Browsers, client: TestClient
) -> None:
    """The form trims its inputs and shows a null profile field empty: a description with
    surrounding spaces and a null threshold read as changes and were audited."""
    profile = {"preset": "scanner", "degree": 4, "max_s_r_um": None, "max_r_max_um": 2}
    device = make_device(client, profile, name="Film scanner C", description="  hall B  \n")
    stored = api(client, f"/v1/devices/{device}")
    assert (stored["description"], stored["profile"]) == ("  hall B  \n", profile)
    events = api(client, f"/v1/devices/{device}/audit")["items"]
    page = browsers.admin.get(f"/ui/devices/{device}/edit")
    form = form_values(page.text)
    assert (form["name"], form["description"], form["max_s_r_um"]) == (
        "Film scanner C",
        "  hall B  \n",
        "",
    )
    r = browsers.admin.post(f"/ui/devices/{device}/edit", data=form)
    assert r.status_code == 303 and r.headers["location"].endswith("?saved=unchanged")
    assert api(client, f"/v1/devices/{device}") == stored
    assert api(client, f"/v1/devices/{device}/audit")["items"] == events

    # A real edit is still one, and only what was edited is recorded.
    r = browsers.admin.post(f"/ui/devices/{device}/edit", data={**form, "description": "hall C"})
    assert r.status_code == 303 and r.headers["location"].endswith("?saved=saved")
    changed = api(client, f"/v1/devices/{device}")
    assert (changed["description"], changed["profile"]) == ("hall C", profile)
    latest = api(client, f"/v1/devices/{device}/audit")["items"]
    assert len(latest) == len(events) + 1 and latest[0]["action"] == "device.update"
    assert latest[0]["data"] == {
        "before": {"description": "  hall B  \n"},
        "after": {"description": "hall C"},
    }


# ----------------------------------------------------------------------------- audit log


def test_audit_log_pages_show_reasons_and_keys_by_label_to_admins(
    browsers: Browsers, client: TestClient, keys: Keys
) -> None:
    device = make_device(client, {"preset": "scanner", "auto_activate": False})
    upload(client, device, simulated(seed=3), headers=keys.operator)
    r = client.post(
        f"/v1/devices/{device}/calibrations/1/activate",
        params={"reason": "first plate"},
        headers=ADMIN,
    )
    assert r.status_code == 200
    for k in range(55):
        r = client.patch(f"/v1/devices/{device}", json={"description": f"note {k}"}, headers=ADMIN)
        assert r.status_code == 200
    events = api(client, f"/v1/devices/{device}/audit", limit=500)["items"]
    assert len(events) == 58  # create, calibration, activation, 55 changes
    first = browsers.reader.get(f"/ui/devices/{device}/audit")
    ids = re.findall(r'<tr data-action="([\w.]+)">', first.text)
    assert len(ids) == 50
    assert "note 54" in first.text and "note 4<" not in first.text
    older = re.search(r'href="(/ui/devices/[^"]+/audit\?before=(\d+))" rel="next"', first.text)
    assert older and int(older.group(2)) == events[49]["id"]
    second = browsers.reader.get(older.group(1))
    actions = re.findall(r'<tr data-action="([\w.]+)">', second.text)
    assert actions == ["device.update"] * 5 + [
        "calibration.activate",
        "calibration.create",
        "device.create",
    ]
    assert 'rel="next"' not in second.text and "Newest entries" in second.text
    activation = re.search(r'<tr data-action="calibration.activate">.*?</tr>', second.text, re.S)
    assert activation
    assert '<td class="reason">first plate</td>' in activation.group(0)
    assert "v1 made active" in activation.group(0)
    made = re.search(r'<tr data-action="calibration.create">.*?</tr>', second.text, re.S)
    operator = next(e["actor"] for e in events if e["action"] == "calibration.create")
    assert made and f'<td class="actor"><code>{operator}</code></td>' in made.group(0)
    as_admin = browsers.admin.get(older.group(1)).text
    made = re.search(r'<tr data-action="calibration.create">.*?</tr>', as_admin, re.S)
    assert made and '>test operator</span> <span class="muted">(operator)</span>' in made.group(0)
    assert browsers.reader.get("/ui/devices/no-such/audit").status_code == 404
    assert browsers.reader.get(f"/ui/devices/{device}/audit?before=0").status_code == 422


def test_key_labels_and_roles_are_shown_to_admins_only_as_the_api_does(
    browsers: Browsers, client: TestClient, keys: Keys
) -> None:
    """The audit API names keys by id to every role and the keys API lists them to admins
    only: the audit page shows labels and roles to admins, key ids to the others."""
    device = make_device(client, {"preset": "scanner"})
    upload(client, device, simulated(seed=4), headers=keys.operator)
    r = client.get(f"/v1/devices/{device}/audit", headers=keys.reader)
    assert r.status_code == 200
    events = r.json()["items"]
    assert all(set(e) == {"id", "action", "actor", "at", "data"} for e in events)
    assert "test operator" not in r.text and "CALIB_ADMIN_KEY" not in r.text
    operator = next(e["actor"] for e in events if e["action"] == "calibration.create")
    assert client.get("/v1/keys", headers=keys.reader).status_code == 403

    def actors(web: TestClient) -> tuple[str, dict[str, str]]:
        page = web.get(f"/ui/devices/{device}/audit")
        assert page.status_code == 200
        rows = re.findall(
            r'<tr data-action="([\w.]+)">.*?<td class="actor">(.*?)</td>', page.text, re.S
        )
        return page.text, dict(rows)

    for web in (browsers.reader, browsers.operator):
        text, cells = actors(web)
        assert cells == {
            "calibration.activate": f"<code>{operator}</code>",  # accepted, so activated
            "calibration.create": f"<code>{operator}</code>",
            "device.create": "<code>key_env_admin</code>",
        }
        assert "by its id (labels and roles are shown to admins, who manage the keys)" in text
        assert "test operator" not in text and "CALIB_ADMIN_KEY" not in text
    text, cells = actors(browsers.admin)
    by_operator = (
        f'<span title="key {operator}">test operator</span> <span class="muted">(operator)</span>'
    )
    assert cells == {
        "calibration.activate": by_operator,
        "calibration.create": by_operator,
        "device.create": '<span title="key key_env_admin">CALIB_ADMIN_KEY</span> '
        '<span class="muted">(admin)</span>',
    }
    assert "by its label and role." in text


def test_an_audit_cursor_beyond_a_database_integer_is_a_422_as_the_apis(
    browsers: Browsers, client: TestClient
) -> None:
    """The id is a 32-bit column: PostgreSQL refused 3000000000 ("integer out of range")."""
    device = make_device(client)
    beyond = MAX_DB_INT + 1
    api_page = client.get(
        f"/v1/devices/{device}/audit", params={"cursor": encode_cursor(beyond)}, headers=ADMIN
    )
    assert api_page.status_code == 422
    for path in (f"/ui/devices/{device}/audit", "/ui/audit"):
        for before in (beyond, 3_000_000_000):
            r = browsers.admin.get(path, params={"before": before})
            assert r.status_code == 422 and r.headers["content-type"].startswith("text/html")
            assert "invalid request: query.before" in r.text
        last = browsers.admin.get(path, params={"before": MAX_DB_INT})
        assert last.status_code == 200
        assert '<tr data-action="device.create">' in last.text


def test_the_service_audit_log_is_for_admins_and_shows_key_events(
    browsers: Browsers, client: TestClient
) -> None:
    made = client.post("/v1/keys", json={"role": "reader", "label": "audited key"}, headers=ADMIN)
    assert made.status_code == 201
    assert browsers.reader.get("/ui/audit").status_code == 403
    page = browsers.admin.get("/ui/audit")
    assert page.status_code == 200
    row = re.search(r'<tr data-action="key.create">.*?</tr>', page.text, re.S)
    assert row and f"key {made.json()['id']} (reader, “audited key”)" in row.group(0)
    assert '<a href="/ui/audit">Audit log</a>' in page.text


# ----------------------------------------------------------------------------- selection


def test_an_auto_calibration_shows_its_selection_table(
    browsers: Browsers, client: TestClient
) -> None:
    device = make_device(client, {"method": "auto"})
    upload(client, device, simulated(repetitions=2, seed=5))
    cal = api(client, f"/v1/devices/{device}/calibrations/1")
    table = cal["report"]["selection"]
    page = browsers.reader.get(f"/ui/devices/{device}/calibrations/1").text
    section = re.search(
        r'<table class="list selection" id="selection-table">.*?</table>', page, re.S
    )
    assert section, "no selection table"
    rows = re.findall(r"<tr( class=\"\w+\")?>\s*<th scope=\"row\">([^<]+)", section.group(0))
    assert [label.strip() for _, label in rows] == [c["label"] for c in table["candidates"]]
    chosen = [label.strip() for cls, label in rows if cls == ' class="chosen"']
    assert chosen == [table["best"]["label"]]
    assert f"Chosen: <strong>{table['best']['label']}</strong>" in page
    inverse = table["inverse"]
    shown = "exact (Newton on the forward map)" if inverse["mode"] == "exact" else "fitted"
    assert (
        f"Inverse: <strong>{shown}</strong> — held-out s<sub>R</sub> of the fitted inverse "
        f"{inverse['fitted_s_R']:.4g}, of the exact inverse {inverse['exact_s_R']:.4g} "
        "(device units)"
    ) in page
    best = next(c for c in table["candidates"] if c["label"] == table["best"]["label"])
    cv = best["cv"]["forward"]
    assert f"{cv['s_R']:.2f} ± {cv['s_R_stderr']:.2f}" in section.group(0)
    tied = sum(1 for c in table["candidates"] if c.get("tied_with_best"))
    assert section.group(0).count("<td>yes</td>") == tied
    # Read twice, the repetitions break no tie: no column of theirs, no sentence.
    assert not any(c.get("repetition_check") for c in table["candidates"])
    assert "held-out repetitions s<sub>R</sub>" not in page
    assert "selection-repetitions" not in page and 'class="n repetitions"' not in page
    plain = make_device(client, {"preset": "scanner"})
    upload(client, plain, simulated(seed=5))
    assert "selection-table" not in browsers.reader.get(f"/ui/devices/{plain}/calibrations/1").text


def test_held_out_repetitions_that_broke_a_tie_are_a_column_of_the_selection_table(
    browsers: Browsers, client: TestClient
) -> None:
    """A film scanner's 9 × 9 plate read five times: several candidates tie on the node
    cross-validation, and their repetition_check s_R is shown beside the tie."""
    plate = Plate(9, 9, 10.0, 10.0)
    film = SimulatedDevice.film_scanner(plate)
    device = make_device(client, {"method": "auto"}, unit="counts")
    upload(client, device, simulate_plate(plate, film, repetitions=5, seed=0).measurement)
    table = api(client, f"/v1/devices/{device}/calibrations/1")["report"]["selection"]
    checked = {
        c["label"]: c["repetition_check"] for c in table["candidates"] if c.get("repetition_check")
    }
    tied = {c["label"] for c in table["candidates"] if c["tied_with_best"]}
    alternatives = {k: v["map_alternative_of"] for k, v in checked.items() if k not in tied}
    assert len(checked) >= 2 and alternatives, checked
    assert all(of in tied for of in alternatives.values()), alternatives
    (nodes,) = {check["nodes"] for check in checked.values()}
    page = browsers.reader.get(f"/ui/devices/{device}/calibrations/1").text
    section = re.search(
        r'<table class="list selection" id="selection-table">.*?</table>', page, re.S
    )
    assert section
    heads = re.findall(r'<th scope="col"[^>]*>(.*?)</th>', section.group(0))
    tied = heads.index("tied with the best")
    assert heads[tied + 1] == "held-out repetitions s<sub>R</sub> (µm)"
    cells = re.findall(
        r'<th scope="row">([^<]+).*?<td class="n repetitions">([^<]*)</td>', section.group(0), re.S
    )
    assert [label.strip() for label, _ in cells] == [c["label"] for c in table["candidates"]]
    for label, cell in cells:
        check = checked.get(label.strip())
        assert cell == (f"{check['s_R']:.3f}" if check else "—"), label
    for label, of in alternatives.items():
        row = re.search(rf'<th scope="row">{re.escape(label)}.*?</tr>', section.group(0), re.S)
        assert row and f"<td>no (another residual map of {of}, checked with it)</td>" in row.group(
            0
        )
    sentence = re.search(r'<p id="selection-repetitions">(.*?)</p>\s*<div class="scroll">', page)
    assert sentence, "no sentence above the table"
    assert sentence.group(1).startswith(
        "This plate was read more than once, so its repetitions broke the ties among the "
        "tied candidates and their alternatives with another residual map"
    )
    assert f"at the same {nodes} nodes" in sentence.group(1)
    assert f"a candidate is {table['tie_rule']}." in page  # the rule it refers to


def test_the_noise_at_missing_nodes_is_a_column_of_the_selection_table(
    browsers: Browsers, client: TestClient
) -> None:
    """A 11 × 11 scanner plate without its corner, read once: each candidate's term at
    the missing nodes, as the report has it, beside the tie, and a sentence saying what
    it is; a complete plate has neither."""
    plate = Plate(11, 11, 10.0, 10.0)
    film = SimulatedDevice.film_scanner(plate)
    device = make_device(client, {"method": "auto"}, unit="counts")
    worn = simulate_plate(plate, film, repetitions=1, seed=0, missing_corner=True)
    upload(client, device, worn.measurement)
    table = api(client, f"/v1/devices/{device}/calibrations/1")["report"]["selection"]
    page = browsers.reader.get(f"/ui/devices/{device}/calibrations/1").text
    section = re.search(
        r'<table class="list selection" id="selection-table">.*?</table>', page, re.S
    )
    assert section
    heads = re.findall(r'<th scope="col"[^>]*>(.*?)</th>', section.group(0))
    assert heads[heads.index("tied with the best") + 1] == "noise at the missing nodes (µm)"
    cells = re.findall(
        r'<th scope="row">([^<]+).*?<td class="n missing-nodes">([^<]*)</td>',
        section.group(0),
        re.S,
    )
    assert [label.strip() for label, _ in cells] == [c["label"] for c in table["candidates"]]
    for (_, cell), candidate in zip(cells, table["candidates"], strict=True):
        term = candidate.get("missing_nodes")
        assert cell == (f"{term['noise_um']:.3f}" if term else "—"), candidate["label"]
    assert '<p id="selection-missing-nodes">This plate has missing nodes' in page
    other = make_device(client, {"method": "auto"}, unit="counts")
    upload(client, other, simulate_plate(plate, film, repetitions=1, seed=0).measurement)
    page = browsers.reader.get(f"/ui/devices/{other}/calibrations/1").text
    assert "missing-nodes" not in page and "noise at the missing nodes" not in page


# ----------------------------------------------------------------------------- stability digits


@pytest.mark.parametrize(
    ("value", "threshold", "shown"),
    [
        (0.6471, 0.648, "0.647"),  # flagged: "0.65" would read above the threshold
        (0.64999, 0.65, "0.64999"),
        (0.6443, 0.6441, "0.644"),  # not flagged: "0.64" would read below "0.644"
        (0.6449, 0.645, "0.64"),  # the usual 2 decimals where they are on the right side
        (0.6451, 0.645, "0.65"),
        (0.645, 0.645, "0.65"),  # at the threshold is not below it
        (0.6401, 0.6403, "0.64"),  # the threshold itself needs 4 decimals: 0.6403
    ],
)
def test_a_ratio_is_never_shown_on_the_wrong_side_of_its_threshold(
    value: float, threshold: float, shown: str
) -> None:
    t_digits = threshold_digits(threshold, [value])
    t_shown = float(f"{threshold:.{t_digits}f}")
    digits = ratio_digits(value, threshold, t_shown)
    assert f"{value:.{digits}f}" == shown
    assert (float(shown) < t_shown) == (value < threshold)


def test_the_shown_threshold_moves_past_no_value() -> None:
    # At 3 decimals 0.64449 reads 0.644, below the flagged 0.64446: one decimal more.
    assert threshold_digits(0.64449, [0.64446]) == 4
    assert threshold_digits(0.64449, [0.3, 0.9]) == 3


def test_stability_table_cells_agree_with_the_flags() -> None:
    quantile = 0.648
    # 0.6471 and 0.64799 are flagged, yet read "0.65" at the usual 2 decimals
    ratios = [[0.6471, 0.648, 0.9], [0.1, 0.64799, 0.6481]]
    report = {
        "plate": {"rows": 2, "cols": 3},
        "stability": {
            "quantile": quantile,
            "ratio_u": ratios,
            "ratio_v": [[1.0] * 3, [1.0] * 3],
            "flagged_nodes": [
                [i, j] for i in range(2) for j in range(3) if ratios[i][j] < quantile
            ],
        },
    }
    table = stability_table(report)
    assert table is not None
    t_digits = threshold_digits(quantile, [v for row in ratios for v in row])
    t_shown = float(f"{quantile:.{t_digits}f}")
    for i, cells in table.rows:
        for j, cell in enumerate(cells):
            flagged = "flagged" in cell.classes
            assert flagged == (ratios[i][j] < quantile)
            assert (float(cell.text) < t_shown) == flagged, (cell.text, t_shown)
