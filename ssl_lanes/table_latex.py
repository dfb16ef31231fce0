"""A table as LaTeX (`ssl-lanes table show NAME --format latex`): one booktabs `table`
environment, the same numbers as the Markdown (mean ± sample std, the paper's number, Δ with its
95 % interval), ready to `\\input` into a paper. Needs `\\usepackage{booktabs}`."""

from __future__ import annotations

import re

from .tables import TableResult

_SPECIAL = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#",
            "_": r"\_", "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}",
            "^": r"\textasciicircum{}"}
_METRIC = re.compile(r"(?P<name>[A-Za-z_]+?)_(?P<k>\d+)")


def escape(text: str) -> str:
    """`text` with LaTeX's special characters escaped."""
    return "".join(_SPECIAL.get(c, c) for c in text)


def metric_tex(metric: str) -> str:
    """`minFDE_6` → `$\\mathrm{minFDE}_{6}$`; other names escaped as text."""
    m = _METRIC.fullmatch(metric)
    if not m:
        return escape(metric)
    return f"$\\mathrm{{{m.group('name').replace('_', '-')}}}_{{{m.group('k')}}}$"


def _num(x: float, digits: int, sign: bool = False) -> str:
    text = f"{x:+.{digits}f}" if sign else f"{x:.{digits}f}"
    return text.replace("-", "$-$").replace("+", "$+$")


def render_latex(res: TableResult) -> str:
    spec = res.spec
    digits = {m: 2 if m in spec.percent else 3 for m in spec.metrics}
    cols = "@{}ll" + "rrr" * len(spec.metrics) + "@{}"
    out = [f"% ssl-lanes table show {spec.name} --format latex",
           "\\begin{table}[t]", "\\centering", "\\small", f"\\begin{{tabular}}{{{cols}}}",
           "\\toprule"]
    head = ["Row", "Seeds"]
    head += [f"\\multicolumn{{3}}{{c}}{{{metric_tex(m)}"
             + (" (\\%)" if m in spec.percent else " (m)") + "}" for m in spec.metrics]
    out.append(" & ".join(head) + " \\\\")
    rules = " ".join(f"\\cmidrule(lr){{{3 + 3 * i}-{5 + 3 * i}}}"
                     for i in range(len(spec.metrics)))
    out.append(rules)
    sub = ["", ""] + ["mean $\\pm$ std", "paper", "$\\Delta$ [95\\,\\% CI]"] * len(spec.metrics)
    out += [" & ".join(sub) + " \\\\", "\\midrule"]
    for rr in res.rows:
        line = [escape(rr.row.label) + (" (ref.)" if rr.reference is None else ""),
                f"{len(rr.seeds)}/{len(res.seeds)}"]
        for m in spec.metrics:
            c, k = rr.cells[m], digits[m]
            s = c.summary
            line.append("--" if s is None else _num(s.mean, k) + (
                "" if s.std is None else f" $\\pm$ {_num(s.std, k)}"))
            line.append("--" if c.paper is None else f"{c.paper:.2f}")
            d = c.delta
            if d is None:
                line.append("--")
            elif d.lo is None or d.hi is None:
                line.append(f"{_num(d.mean, k, True)} ($n = 1$)")
            else:
                line.append(f"{_num(d.mean, k, True)} [{_num(d.lo, k, True)}, "
                            f"{_num(d.hi, k, True)}]")
        out.append(" & ".join(line) + " \\\\")
    h = res.header
    caption = (f"{escape(spec.title)}: mean $\\pm$ sample std over {len(res.seeds)} seeds; "
               "$\\Delta$ = row $-$ reference, paired by seed, with a 95\\,\\% $t$ interval. "
               f"{escape(h['dataset'])}; {escape(h['steps'])} steps of {escape(h['batch'])} "
               f"scenes; revision {escape(h['revision'])}. Paper: {escape(spec.source or 'none')}.")
    out += ["\\bottomrule", "\\end{tabular}", f"\\caption{{{caption}}}",
            f"\\label{{tab:ssl-lanes-{spec.name}}}", "\\end{table}"]
    return "\n".join(out) + "\n"


__all__ = ["escape", "metric_tex", "render_latex"]
