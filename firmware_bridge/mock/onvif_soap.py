"""SOAP 1.2 for the mock ONVIF camera: reading a request, checking its WS-UsernameToken, writing answers.

Stdlib only (`xml.etree`), so the mock runs wherever the bridge's tests run. Answers are written as
text in the ONVIF namespaces with the prefixes ONVIF's documents use (tt, tds, trt, tptz), each element
where the official schema puts it (the tests validate every answer against the XSDs).

WS-UsernameToken: the password digest is `Base64(SHA-1(nonce + created + password))` (OASIS WSS
UsernameToken Profile 1.0, the form ONVIF requires); a plain-text password is accepted too, as ONVIF
allows. A missing or wrong token, or a `Created` more than `MAX_SKEW_S` off the camera's clock, is the
fault ONVIF specifies: `env:Sender` / `ter:NotAuthorized`, HTTP 400.
"""

from __future__ import annotations

import base64
import datetime as dt
import hashlib
import hmac
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from xml.sax.saxutils import escape

SOAP_ENV = "http://www.w3.org/2003/05/soap-envelope"
WSSE = "http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-wssecurity-secext-1.0.xsd"
WSU = "http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-wssecurity-utility-1.0.xsd"
DIGEST = "http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-username-token-profile-1.0#PasswordDigest"
NAMESPACES = {
    "env": SOAP_ENV,
    "tt": "http://www.onvif.org/ver10/schema",
    "tds": "http://www.onvif.org/ver10/device/wsdl",
    "trt": "http://www.onvif.org/ver10/media/wsdl",
    "tptz": "http://www.onvif.org/ver20/ptz/wsdl",
    "ter": "http://www.onvif.org/ver10/error",
}
MAX_SKEW_S = 300.0  # cameras commonly refuse a digest created more than 5 minutes off their clock


class SoapFault(Exception):
    """An answer that is a SOAP fault: `code` (env:Sender / env:Receiver), ONVIF `subcodes`, `reason`."""

    def __init__(self, reason: str, subcodes: tuple[str, ...] = (), code: str = "env:Sender") -> None:
        super().__init__(reason)
        self.reason, self.subcodes, self.code = reason, subcodes, code

    @property
    def http_status(self) -> int:
        return 400 if self.code == "env:Sender" else 500


@dataclass(frozen=True)
class Request:
    """One SOAP request: the operation (the body's first element, local name), that element, and the
    security header's token (None: none was sent)."""

    operation: str
    namespace: str
    body: ET.Element
    token: ET.Element | None


def parse_request(data: bytes) -> Request:
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise SoapFault(f"the request is not well-formed XML ({exc})", ("ter:WellFormed",)) from None
    body = root.find(f"{{{SOAP_ENV}}}Body")
    if root.tag != f"{{{SOAP_ENV}}}Envelope" or body is None or len(body) == 0:
        raise SoapFault("not a SOAP 1.2 envelope with a body", ("ter:WellFormed",))
    first = body[0]
    if first.tag.startswith("{"):
        namespace, _, operation = first.tag[1:].partition("}")
    else:
        namespace, operation = "", first.tag
    token = root.find(f"{{{SOAP_ENV}}}Header/{{{WSSE}}}Security/{{{WSSE}}}UsernameToken")
    return Request(operation, namespace, first, token)


def check_token(token: ET.Element | None, user: str, password: str, now: dt.datetime | None = None) -> None:
    """Accept a UsernameToken for `user`/`password`; SoapFault NotAuthorized otherwise."""
    refused = SoapFault("Sender not Authorized", ("ter:NotAuthorized",))
    if token is None:
        raise refused
    name = (token.findtext(f"{{{WSSE}}}Username") or "").strip()
    given = token.find(f"{{{WSSE}}}Password")
    if given is None or not hmac.compare_digest(name, user):
        raise refused
    text = (given.text or "").strip()
    if given.get("Type", "").endswith("#PasswordDigest"):
        nonce_b64 = token.findtext(f"{{{WSSE}}}Nonce") or ""
        created = (token.findtext(f"{{{WSU}}}Created") or "").strip()
        try:
            nonce = base64.b64decode(nonce_b64, validate=True)
            stamp = dt.datetime.fromisoformat(created.replace("Z", "+00:00"))
        except ValueError:
            raise refused from None
        if stamp.tzinfo is None:
            stamp = stamp.replace(tzinfo=dt.timezone.utc)
        now = now or dt.datetime.now(dt.timezone.utc)
        if abs((now - stamp).total_seconds()) > MAX_SKEW_S:
            raise refused
        expected = base64.b64encode(hashlib.sha1(nonce + created.encode() + password.encode()).digest())
        if not hmac.compare_digest(expected.decode(), text):
            raise refused
    elif not hmac.compare_digest(text, password):
        raise refused


def digest(nonce: bytes, created: str, password: str) -> str:
    """The PasswordDigest a client sends (for tests that build a token by hand)."""
    return base64.b64encode(hashlib.sha1(nonce + created.encode() + password.encode()).digest()).decode()


def envelope(body_xml: str) -> bytes:
    """A SOAP 1.2 envelope around `body_xml`, with every ONVIF prefix declared on the root."""
    declared = " ".join(f'xmlns:{p}="{ns}"' for p, ns in NAMESPACES.items())
    return (f'<?xml version="1.0" encoding="UTF-8"?>\n<env:Envelope {declared}><env:Body>{body_xml}'
            f"</env:Body></env:Envelope>").encode()


def fault_envelope(fault: SoapFault) -> bytes:
    """SOAP 1.2 fault: Code/Value, nested Subcodes, Reason/Text."""
    inner = ""
    for subcode in reversed(fault.subcodes):
        inner = f"<env:Subcode><env:Value>{subcode}</env:Value>{inner}</env:Subcode>"
    return envelope(
        f"<env:Fault><env:Code><env:Value>{fault.code}</env:Value>{inner}</env:Code>"
        f'<env:Reason><env:Text xml:lang="en">{escape(fault.reason)}</env:Text></env:Reason></env:Fault>'
    )


# ---- reading request values ----------------------------------------------------------------------
def child(element: ET.Element, path: str) -> ET.Element | None:
    """`path` of local names ("Position/PanTilt") under `element`, in any namespace."""
    found: ET.Element | None = element
    for name in path.split("/"):
        if found is None:
            return None
        found = next((c for c in found if c.tag.rpartition("}")[2] == name), None)
    return found


def text(element: ET.Element, path: str, default: str = "") -> str:
    found = child(element, path)
    return default if found is None or found.text is None else found.text.strip()


def number(element: ET.Element | None, attribute: str) -> float | None:
    """A float attribute (x, y) of a vector element; None when the element or attribute is absent."""
    if element is None or element.get(attribute) is None:
        return None
    try:
        return float(element.get(attribute, ""))
    except ValueError:
        raise SoapFault(f"{attribute}={element.get(attribute)!r} is not a number",
                        ("ter:InvalidArgVal",)) from None


def duration_s(value: str) -> float | None:
    """An xs:duration of seconds and minutes ("PT1.5S", "PT1M") in seconds; None for ""."""
    if not value:
        return None
    body = value.strip().upper()
    if not body.startswith("PT"):
        raise SoapFault(f"timeout {value!r} is not a duration like PT1S", ("ter:InvalidArgVal",))
    total, digits = 0.0, ""
    for char in body[2:]:
        if char.isdigit() or char == ".":
            digits += char
        elif char in "HMS" and digits:
            total += float(digits) * {"H": 3600, "M": 60, "S": 1}[char]
            digits = ""
        else:
            raise SoapFault(f"timeout {value!r} is not a duration like PT1S", ("ter:InvalidArgVal",))
    return total


def utc_datetime_xml(now: dt.datetime) -> str:
    """tt:DateTime content (Time, then Date, as the schema orders them)."""
    return (f"<tt:Time><tt:Hour>{now.hour}</tt:Hour><tt:Minute>{now.minute}</tt:Minute>"
            f"<tt:Second>{now.second}</tt:Second></tt:Time><tt:Date><tt:Year>{now.year}</tt:Year>"
            f"<tt:Month>{now.month}</tt:Month><tt:Day>{now.day}</tt:Day></tt:Date>")
