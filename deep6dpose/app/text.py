"""Untrusted strings (object names from a dataset's models_info.json, checkpoint summary fields, file names,
paths in messages) shown as text: Streamlit renders st.markdown, st.warning, st.error, captions and subheaders as
Markdown, where ``![x](http://host/a.png)`` makes the browser fetch another host and a backtick escapes a code
span.

:func:`md_escape`: every Markdown and HTML character backslash-escaped (the string shows as typed).
:func:`neutralize`: for whole messages, which tests and users read verbatim: only what can fetch, link or inject
(images, links and link definitions, bare URLs that GFM turns into links, HTML, code spans) is escaped.

>>> md_escape("a_b `x` ![i](http://h/i.png)")
'a\\\\_b \\\\`x\\\\` \\\\!\\\\[i\\\\]\\\\(http\\\\://h/i\\\\.png\\\\)'
>>> neutralize("f.png: ![i](http://h/i.png) <img src=x>")
'f.png: !\\\\[i]\\\\(http:\\\\/\\\\/h/i.png) \\\\<img src=x>'
"""

from __future__ import annotations

import re
from typing import Any

_MARKDOWN = re.compile(r"([\\`*_{}\[\]()<>#+\-.!|~$&:])")
_SCHEME = re.compile(r"(?<=[A-Za-z0-9])://")  # the scheme of a bare URL
_WWW = re.compile(r"\bwww\.", re.IGNORECASE)


def md_escape(s: Any) -> str:
    """``s`` as text inside Markdown: every special character backslash-escaped, newlines as spaces."""
    return _MARKDOWN.sub(r"\\\1", str(s).replace("\r", " ").replace("\n", " "))


def neutralize(s: Any) -> str:
    """A message with its images, links, HTML tags and code spans disarmed, the rest left as it reads."""
    s = str(s).replace("\\", "\\\\")
    s = s.replace("![", "!\\[").replace("](", "]\\(").replace("]:", "]\\:").replace("<", "\\<").replace("`", "\\`")
    s = _SCHEME.sub(r":\\/\\/", s)  # http://host: GFM would link it; http:\/\/ reads the same
    return _WWW.sub(lambda m: m.group(0)[:-1] + "\\.", s)


def os_error_line(e: OSError, path: Any) -> str:
    """One line for a file-system error (PermissionError, an unreadable file, ...): the path at fault (the
    error's own, else ``path``) and the reason, never a traceback; made safe for Markdown."""
    where = e.filename if getattr(e, "filename", None) else path
    return neutralize(f"{where}: cannot read ({e.strerror or type(e).__name__})")
