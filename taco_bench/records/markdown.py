"""Text from a record or a stamp, made safe to put in a cell of the leaderboard page.

Everything a record or stamp says is the submitter's text (a method's name, a target's
task, the taco-bench version and commit a stamp names), and the page is Markdown that
GitHub renders, HTML included. Put there as it is, a ``|`` adds table cells, a newline
ends the table, ``<script>`` or ``<img>`` is raw HTML and ``[text](url)`` a link. So every
such piece goes through :func:`cell_text`, which makes it read as the text it is.
"""

from __future__ import annotations

import html
import re

# Markdown's punctuation that can make a link or image, a code span, an emphasis or a
# cell: each is written backslash-escaped (GitHub shows the character itself). Not "_":
# inside a word (plugin:my_method) it emphasises nothing, and names keep their look.
_MARKDOWN = re.compile(r"([\\`*\[\]|])")
_LINE_BREAKS = re.compile(r"[\r\n\t\v\f\u2028\u2029\x85]+")


def cell_text(text: object) -> str:
    """``text`` as it reads, for a table cell: one line, no HTML, no Markdown markup."""
    one_line = _LINE_BREAKS.sub(" ", str(text))
    return _MARKDOWN.sub(r"\\\1", html.escape(one_line, quote=False))
