"""report.html / report.pdf from a processed folder (fixture output, schema of contract section 2)."""

import json
import math
import re

import pytest

from arcs.report import ReportOptions, write_report
from arcs.report.data import load_output
from arcs.report.html import match_posted
from arcs.session import Posted

from .fixture import make_output


def _alerts(html: str) -> str:
    """The alert block at the top of the report."""
    return html[html.index('id="alerts"'):html.index('id="summary"')]


def _with_doubt(tmp_path, field, why):
    """The report of a sample output whose first structure says ``field``
    (``why``) and whose others do not: (html, the structure table, the
    first structure's section, the second's or None)."""
    out = make_output(tmp_path, with_session=False)
    res = json.loads((out / "results.json").read_text())
    res["structures"][0][field] = why
    for st in res["structures"][1:]:
        st[field] = None
    (out / "results.json").write_text(json.dumps(res))
    write_report(out, ReportOptions(pdf=False, render_3d=False))
    html = (out / "report.html").read_text(encoding="utf-8")
    table = html[html.index('id="structure-table"'):]

    def section(sid):
        part = html[html.index(f'id="structure-{sid}"'):]
        return part[:part.index("</section>")]

    second = section(res["structures"][1]["id"]) if len(res["structures"]) > 1 else None
    return html, table[:table.index("</table>")], section(res["structures"][0]["id"]), second


def test_html_is_self_contained(rendered):
    html = (rendered / "report.html").read_text(encoding="utf-8")
    # nothing fetched: no external src/href, no <link>, no script src
    assert not re.search(r'(?<![\w-])(src|href)\s*=\s*"(?!data:|#)', html)
    assert "<link" not in html and "@import" not in html
    assert "url(http" not in html
    # figures are inline: 3 cross-sections (1 + 2 lanes), 2 profiles, 2 plans
    assert html.count('<svg xmlns="http://www.w3.org/2000/svg"') == 7
    assert html.count('<canvas class="v3d"') == 2
    assert html.count("data:image/png;base64,") == 2   # print fallback of the 3D view


def test_structure_table_numbers(rendered):
    html = (rendered / "report.html").read_text(encoding="utf-8")
    table = html[html.index('id="structure-table"'):html.index('id="posted"')]
    res = json.loads((rendered / "results.json").read_text())
    for s in res["structures"]:
        for ln in s["lanes"]:
            assert f"{ln['clearance_m']:.3f} m" in table
            assert f"±{ln['uncertainty_m']:.3f} m" in table
            assert f"{ln['chainage_m']:.2f} m" in table
            assert f"{ln['from_start_m']:.2f} m" in table
            assert f"{ln['offset_from_left_border_m']:.2f} m" in table
    assert "2011-08-22 10:15 UTC" in html and "J. Citizen" in html
    assert "1234.5 m" in html


def test_below_posted_flagged_at_top(make):
    out, html = make(apb_clearance=4.381, apb_posted=4.4)
    top = _alerts(html)
    assert "Below posted clearance (1)" in top
    assert "Tunnel entrance APB (structure 1)" in top and "4.381 m" in top and "0.019 m" in top
    # the tunnel (4.537 >= 4.4) is not flagged
    assert "structure 2" not in top.split("Check these structures")[0]


def test_no_flag_when_above_posted(make):
    out, html = make(apb_clearance=4.532, apb_posted=4.4)
    assert "Below posted clearance" not in _alerts(html)
    assert "No structure measures below its posted clearance" in _alerts(html)


def test_rule_sets_change_sign_values(make):
    _, metric = make(report=ReportOptions(rules="metric", margin_m=0.1))
    table = metric[metric.index('id="structure-table"'):metric.index('id="posted"')]
    assert ">4.4 m<" in table and ">4.3 m<" in table     # 4.537-0.1 -> 4.4; 4.432-0.1 -> 4.3
    _, mutcd = make(report=ReportOptions(rules="mutcd", allowance_in=3, units="feet-inches"))
    table = mutcd[mutcd.index('id="structure-table"'):mutcd.index('id="posted"')]
    # 4.537 m = 178.62 in; minus 3 in = 175.62 -> 175 in = 14'7"
    assert "14′ 7″" in table
    # measured values shown rounded down to 0.1 in: 178.62 -> 14' 10.6"
    assert "14′ 10.6″" in table
    assert "US MUTCD 2C.27" in mutcd


def test_manifest_text_is_escaped(make):
    evil = '<script>alert("x")</script> & <b>bold</b>'
    _, html = make(route=evil, operator="<img src=x onerror=alert(1)>", posted_name="APB <i>x</i>")
    assert "<script>alert(" not in html
    assert "&lt;script&gt;alert(" in html
    assert "<img src=x" not in html and "&lt;img src=x onerror=alert(1)&gt;" in html
    assert "<i>x</i>" not in html and "APB &lt;i&gt;x&lt;/i&gt;" in html


def test_missing_details_and_session_degrade(tmp_path):
    out = make_output(tmp_path, with_details=False, with_session=False)
    write_report(out, ReportOptions(pdf=False, render_3d=False))
    html = (out / "report.html").read_text(encoding="utf-8")
    assert "4.537 m" in html
    assert "no detail file structure_2.npz" in html
    assert "no session_dir" in html
    assert "<canvas class=\"v3d\" data-src=\"v3d-data" not in html


def test_bad_results_is_a_user_error(tmp_path):
    from arcs.cli import main

    (tmp_path / "results.json").write_text('{"session": "x"}')
    with pytest.raises(SystemExit) as e:
        main(["report", str(tmp_path), "--no-pdf"])
    assert e.value.code == 2
    (tmp_path / "results.json").write_text("{not json")
    with pytest.raises(SystemExit) as e:
        main(["report", str(tmp_path)])
    assert e.value.code == 2


def test_posted_matching():
    structures = [{"id": 1, "start_chainage_m": 100.0, "end_chainage_m": 101.0},
                  {"id": 2, "start_chainage_m": 120.0, "end_chainage_m": 300.0}]
    signs = [Posted("a", 99.0, 4.4), Posted("b", 150.0, 4.6), Posted("c", 900.0, 5.0)]
    m = match_posted(structures, signs, 25.0)
    assert [p.name for p in m[1]] == ["a"] and [p.name for p in m[2]] == ["b"]
    assert [p.name for p in m[-1]] == ["c"]


def test_loader_reads_details(tmp_path):
    out = make_output(tmp_path)
    sv = load_output(out)
    ld = sv.details[2].lanes[1]
    assert ld.min_offset_m == pytest.approx(1.81)
    assert ld.min_under_z_m - ld.min_road_z_m == pytest.approx(4.537)
    assert sv.session.route.startswith("Eastern Distributor")


def test_pdf_pages_a4_and_text(rendered):
    pypdf = pytest.importorskip("pypdf")
    r = pypdf.PdfReader(str(rendered / "report.pdf"))
    n = len(r.pages)
    # summary/table pages + one page (at least) per structure + quality
    assert n >= 4
    for p in r.pages:
        w, h = float(p.mediabox.width), float(p.mediabox.height)
        assert abs(w - 595.28) < 1 and abs(h - 841.89) < 1     # A4 in points
    first = r.pages[0].extract_text() + r.pages[1].extract_text()
    assert "Structures and lane clearances" in first
    assert "4.537 m" in first and "430.13 m" in first
    assert f"Page 1 of {n}" in r.pages[0].extract_text()
    text = "".join(p.extract_text() for p in r.pages)
    assert "Structure 2: Tunnel" in text and "Data quality" in text


def test_unknown_boundaries_and_gaps_give_no_nan_in_figures(tmp_path):
    """Lane boundaries NaN (not tracked), NaN profile bins: figures skip them, no NaN coordinates."""
    import numpy as np

    out = make_output(tmp_path)
    p = out / "details" / "structure_2.npz"
    z = dict(np.load(p))
    z["bounds_offset_m"] = np.array([0.0, 3.5, np.nan])
    z["lane1_profile_raw_clearance_m"][::7] = np.nan
    z["plan_clearance_m"][::5] = np.nan
    np.savez(p, **z)
    res = json.loads((out / "results.json").read_text())
    res["structures"][1]["lanes"][1]["chainage_m"] = None
    (out / "results.json").write_text(json.dumps(res))
    write_report(out, ReportOptions(pdf=False, render_3d=False))
    html = (out / "report.html").read_text(encoding="utf-8")
    svgs = re.findall(r"<svg .*?</svg>", html, re.S)
    assert len(svgs) >= 6
    for svg in svgs:
        assert not re.search(r"nan|inf", re.sub(r"<title>.*?</title>|<text[^>]*>.*?</text>", "", svg)), svg[:300]


def test_process_hook_options_dict(tmp_path):
    """arcs process calls write_report(out, hook_options_dict): unknown keys ignored, pdf honoured."""
    from arcs.report.models import write_ply

    out = make_output(tmp_path)
    import numpy as np
    xyz = np.random.default_rng(0).uniform(0, 10, (500, 3))
    write_ply(out / "model.ply", xyz, np.ones(500), np.full(500, 2, np.uint8))
    got = write_report(out, {"pdf": False, "mixed": True, "points": False, "quiet": True,
                             "chunk_seconds": 10.0, "render_3d": False})
    assert set(got) == {"html", "las"}
    assert not (out / "report.pdf").exists()
    laspy = pytest.importorskip("laspy")
    las = laspy.read(out / "model.las")
    assert len(las) == 500 and set(np.unique(las.classification)) == {17}


def test_quality_section(make):
    _, html = make()
    q = html[html.index('id="quality"'):]
    assert "Stream health" in q and "Clock fits" in q and "Odometer slip events" in q
    assert "31.52 s" in q                     # IMU gap, from the survey start (host_ref_s)
    assert "12.4" in q and "0.93" in q        # drift ppm, residual max ms
    top = _alerts(html)
    assert "lms111: crc failures: 1" in top and "lms4000: 2 gap(s)" in top
    assert "vibration above" not in top
    _, html = make(vibration_exceeded=True)
    assert "vibration above the scanners&#39; 5 g limit" in _alerts(html)   # ' is escaped


def test_within_two_sigma_of_posted_is_a_caution(make):
    # APB 4.415 m +- 0.011 m against a 4.4 m sign: not below, but within 2 sigma
    _, html = make(apb_clearance=4.415, apb_posted=4.4)
    top = _alerts(html)
    assert "Below posted clearance" not in top
    assert "within 2σ of the posted 4.400 m" in top


def test_unseen_road_side_is_a_caution(tmp_path):
    # arcs process marks a structure under which the profile scanner could
    # not see one side of the road (its mounting): the report says so
    out = make_output(tmp_path, with_session=False)
    res = json.loads((out / "results.json").read_text())
    res["structures"][0]["unseen_road_side"] = "right"
    (out / "results.json").write_text(json.dumps(res))
    write_report(out, ReportOptions(pdf=False, render_3d=False))
    top = _alerts((out / "report.html").read_text(encoding="utf-8"))
    (line,) = [li for li in top.split("<li>") if "does not see the road" in li]
    assert "(structure 1): the profile scanner's mounting does not see the road on the right" in \
        line.replace("&#39;", "'")


def test_lane_count_doubt_is_shown_by_the_structure(tmp_path):
    # results.json lane_count_doubt: the number of lanes is not fixed by the
    # data; the report says so in the cautions, under the structure's rows
    # of the lane table and in the structure's section, and not elsewhere
    why = ("3.4 m of road right of lane 2 lies in no lane: no painted line, road edge or wall ends "
           "lane 2 there (its right boundary is placed at the lane width)")
    html, table, first, second = _with_doubt(tmp_path, "lane_count_doubt", [why])
    assert f"(structure 1): lane count not fixed: {why}" in _alerts(html)
    assert table.count("Lane count not fixed") == 1
    assert f'<tr class="doubt"><td colspan="14">Lane count not fixed: {why}.</td></tr>' in table
    assert "Lane count not fixed</strong>: " + why in first
    assert second is None or "Lane count not fixed" not in second


def test_kind_doubt_is_shown_by_the_structure_kind(tmp_path):
    # results.json kind_doubt: the evidence admits another kind; the report
    # says so in the cautions, next to the kind in the lane table and in the
    # structure's heading, and not for the other structures
    why = ("walls from the ground to the ceiling on both sides over 45 % of its length: a tunnel "
           "needs 60 %; reported as a bridge")
    html, table, first, second = _with_doubt(tmp_path, "kind_doubt", why)
    assert f"(structure 1): kind not fixed: {why}" in _alerts(html)
    assert table.count("kind doubtful") == 1
    assert "(doubtful)</span></h2>" in first
    assert "Kind not fixed</strong>: " + why in first
    assert second is None or "Kind not fixed" not in second


def test_structure_coverage_is_stated(tmp_path):
    # how far apart each scanner's scans were along the structure (field
    # fact: a thin object can fall between two scans)
    out = make_output(tmp_path, with_session=False)
    res = json.loads((out / "results.json").read_text())
    res["structures"][0]["coverage"] = {
        "lms111": {"scans": 12, "spacing_m": 0.389, "max_gap_m": 0.617, "points": 4000},
        "lms4000": {"scans": 0, "spacing_m": None, "max_gap_m": None, "points": 0},
        "lms4001": {"scans": 17, "spacing_m": 0.034, "max_gap_m": 0.035, "points": 0},
        "lms511": {"scans": 1, "spacing_m": None, "max_gap_m": None, "points": 90, "spacing_near_m": 0.311}}
    (out / "results.json").write_text(json.dumps(res))
    write_report(out, ReportOptions(pdf=False, render_3d=False))
    html = (out / "report.html").read_text(encoding="utf-8")
    first = html[html.index('id="structure-1"'):]
    first = first[:first.index("</section>")]
    assert "Scans along the structure: lms111 every 0.39 m (largest gap 0.62 m); lms4001 no return from it; lms511 one scan (0.31 m apart here)." in first
    assert "lms4000 every" not in first            # it did not see the structure
    if len(res["structures"]) > 1:                  # no coverage given: no line
        second = html[html.index(f'id="structure-{res["structures"][1]["id"]}"'):]
        assert "Scans along the structure" not in second[:second.index("</section>")]


def test_a_lane_that_may_be_lower_is_a_caution(tmp_path):
    # results.json may_be_lower: another lane's minimum rests on a thin part
    # hanging lower than this lane's minimum, which may have fallen between
    # its scans: a caution at the top naming both lanes, and the lane's row
    out = make_output(tmp_path, with_session=False)
    res = json.loads((out / "results.json").read_text())
    tun = res["structures"][1]
    tun["lanes"][0].update(thin_minimum=True, min_scans=1)
    tun["lanes"][1]["may_be_lower"] = {"lane": 1, "by_m": 0.412}
    tun["coverage"] = {"lms111": {"scans": 3, "spacing_m": 0.246, "max_gap_m": 0.25, "points": 900}}
    (out / "results.json").write_text(json.dumps(res))
    write_report(out, ReportOptions(pdf=False, render_3d=False))
    html = (out / "report.html").read_text(encoding="utf-8")
    top = _alerts(html)
    assert "parts thin along the road (seen by one or a few scans) can fall between scans (lms111 every 0.25 m" in top
    left = math.floor((tun["lanes"][1]["clearance_m"] - 0.412) * 1000 + 1e-6) / 1000
    assert ("Lane 2 may be lower than measured: a part like the one the minimum of lane 1 lies under, over "
            f"this lane at the same height, would leave {left:.3f} m (0.412 m less).") in top
    # its own thin part, elsewhere across the lane
    tun["lanes"][0]["may_be_lower"] = {"lane": 1, "by_m": 0.061}
    (out / "results.json").write_text(json.dumps(res))
    write_report(out, ReportOptions(pdf=False, render_3d=False))
    html = (out / "report.html").read_text(encoding="utf-8")
    left1 = math.floor((tun["lanes"][0]["clearance_m"] - 0.061) * 1000 + 1e-6) / 1000
    assert ("Lane 1 may be lower than measured: a part like the one its own minimum lies under, elsewhere "
            f"across the lane at the same height, would leave {left1:.3f} m (0.061 m less).") in _alerts(html)
    table = html[html.index('id="structure-table"'):]
    table = table[:table.index("</table>")]
    assert table.count("may be lower") == 2
    sec = html[html.index('id="structure-2"'):]
    assert "seen by few scans, in lane 1 (1 lms111 scan)" in sec[:sec.index("</section>")]
    # a minimum at the floor of the search height
    tun["lanes"][0]["at_search_floor"] = True
    (out / "results.json").write_text(json.dumps(res))
    write_report(out, ReportOptions(pdf=False, render_3d=False))
    assert "the minimum of lane 1 lies at the bottom of the clearance search height" in \
        _alerts((out / "report.html").read_text(encoding="utf-8"))
    # without it, no such caution
    out2 = make_output(tmp_path / "plain", with_session=False)
    write_report(out2, ReportOptions(pdf=False, render_3d=False))
    html2 = (out2 / "report.html").read_text(encoding="utf-8")
    assert "thin along the road" not in html2 and "may be lower" not in html2
    assert "bottom of the clearance search height" not in html2


def test_posted_value_from_results_json(tmp_path):
    """arcs process attaches the posted sign to a structure (name, posted_clearance_m): the report uses it."""
    out = make_output(tmp_path, with_session=False)
    res = json.loads((out / "results.json").read_text())
    res["structures"][1].update(name="Harbour tunnel", posted_clearance_m=4.6, below_posted=True)
    (out / "results.json").write_text(json.dumps(res))
    write_report(out, ReportOptions(pdf=False, render_3d=False))
    html = (out / "report.html").read_text(encoding="utf-8")
    top = _alerts(html)
    assert "Below posted clearance (1)" in top
    assert "Harbour tunnel (structure 2): measured 4.537 m is BELOW the posted 4.600 m by 0.063 m" in top


def test_an_untrusted_lane_is_no_structure_clearance_and_a_caution(tmp_path):
    # results.json trusted/doubt: a lane over a wall reads 2.51 m; the report
    # neither calls the structure below its posted clearance on it nor hides it
    out = make_output(tmp_path)
    res = json.loads((out / "results.json").read_text())
    st = res["structures"][0]
    low = dict(st["lanes"][-1], lane=len(st["lanes"]) + 1, clearance_m=2.51, trusted=False,
               at_search_floor=True, doubt="something stands beside the road inside it")
    st["lanes"].append(low)
    res["road_facts"] = [{"from_chainage_m": 0.0, "lanes": 3, "lane_width_m": 3.5, "applied_m": 10.0,
                          "contradicted_m": 10.0, "warning": "road facts from 0 m (3 lanes of 3.5 m) "
                          "contradicted by the data: 2 lanes seen over 10 m; the facts are used"}]
    (out / "results.json").write_text(json.dumps(res))
    write_report(out, ReportOptions(pdf=False, render_3d=False))
    html = (out / "report.html").read_text(encoding="utf-8")
    top = _alerts(html).replace("&#39;", "'")
    assert "2.510 m is BELOW" not in top
    assert f"lane {low['lane']} is not trusted and is not the structure's clearance: something stands" in top
    assert "road facts from 0 m (3 lanes of 3.5 m) contradicted by the data" in top
    assert "not trusted</span>" in html
