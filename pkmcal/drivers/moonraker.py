"""Klipper through Moonraker's HTTP API (no serial port).

Moonraker (the API server beside Klipper, port 7125 by default) runs G-code
with ``POST /printer/gcode/script`` and the JSON body ``{"script": "G28"}``:
the request returns ``{"result": "ok"}`` once the G-code has *completed*, or
an HTTP error (400/500) whose JSON body ``{"error": {"message": ...}}`` holds
Klipper's message. ``G1`` completes when the move is queued, so
:meth:`MoonrakerController.wait_until_stopped` sends ``M400`` like the serial
driver. The position comes from ``GET /printer/objects/query?toolhead=position``
and the emergency stop is ``POST /printer/emergency_stop`` (an ``M112`` sent as
a script would wait behind the queued G-code; the endpoint acts at once).

Only the standard library is used (``urllib``); proxies from the environment
are ignored, as the printer is on the local network.
"""

from __future__ import annotations

import json
import socket
import urllib.error
import urllib.parse
import urllib.request
from http.client import HTTPException

import numpy as np

from pkmcal.common.checks import positive
from pkmcal.drivers.base import DeviceError
from pkmcal.drivers.controller import HALT_RE, FirmwareError, GcodeMachine
from pkmcal.drivers.safety import Envelope

__all__ = ["MoonrakerTransport", "MoonrakerController"]


class MoonrakerTransport:
    """Requests to one Moonraker instance.

    Parameters
    ----------
    base_url : str
        ``http://host:7125`` (a bare ``host`` or ``host:port`` gets ``http://``).
    timeout : float
        Default time limit of a request [s].
    api_key : str, optional
        Sent as ``X-Api-Key`` when Moonraker requires authorisation.
    """

    def __init__(self, base_url: str, timeout: float = 10.0, *, api_key: str | None = None):
        url = str(base_url).strip()
        if "://" not in url:
            url = "http://" + url
        parts = urllib.parse.urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            raise ValueError(f"Moonraker address must look like http://host:7125, got {base_url!r}")
        self.base_url = url.rstrip("/")
        self.timeout = positive(timeout, "timeout", unit="s")
        self.api_key = api_key
        self._opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))

    def __repr__(self) -> str:
        return f"MoonrakerTransport({self.base_url!r})"

    def request(self, method: str, path: str, *, body: dict | None = None, query: str = "",
                timeout: float | None = None, what: str | None = None, firmware: bool = False):
        """One request; returns the ``result`` of the JSON answer.

        Raises
        ------
        FirmwareError
            ``firmware=True`` and Moonraker answered with an HTTP error: the
            message is Klipper's, verbatim.
        DeviceError
            Moonraker unreachable, no answer within the timeout, another HTTP error.
        """
        t = self.timeout if timeout is None else float(timeout)
        url = self.base_url + path + (f"?{query}" if query else "")
        what = what or f"{method} {path}"
        headers = {"Accept": "application/json"}
        data = None
        if body is not None:
            data = json.dumps(body).encode("utf-8")
            headers["Content-Type"] = "application/json"
        if self.api_key:
            headers["X-Api-Key"] = self.api_key
        req = urllib.request.Request(url, data=data, method=method, headers=headers)
        try:
            with self._opener.open(req, timeout=t) as resp:
                text = resp.read()
        except urllib.error.HTTPError as exc:
            message = _error_message(exc)
            if firmware:
                raise FirmwareError(f"Klipper (Moonraker at {self.base_url}) answered '{what}' with HTTP "
                                    f"{exc.code}: {message}", message, command=what,
                                    halted=bool(HALT_RE.search(message))) from None
            raise DeviceError(f"Moonraker at {self.base_url} refused '{what}' (HTTP {exc.code}): {message}") from None
        except (TimeoutError, socket.timeout):
            raise DeviceError(f"Moonraker at {self.base_url} did not answer '{what}' within {t:g} s; check that "
                              "Klipper runs and the machine is not stuck, then resume the session") from None
        except urllib.error.URLError as exc:
            if isinstance(exc.reason, (TimeoutError, socket.timeout)):
                raise DeviceError(f"Moonraker at {self.base_url} did not answer '{what}' within {t:g} s; check "
                                  "that Klipper runs and the machine is not stuck") from None
            raise DeviceError(f"cannot reach Moonraker at {self.base_url} ({exc.reason}); check the address and "
                              "port (default 7125) and that Moonraker runs") from None
        except (HTTPException, OSError) as exc:
            raise DeviceError(f"lost the connection to Moonraker at {self.base_url} during '{what}' ({exc})") from None
        try:
            answer = json.loads(text)
        except ValueError:
            raise DeviceError(f"Moonraker at {self.base_url} answered '{what}' with something that is not JSON: "
                              f"{text[:200]!r}") from None
        if not isinstance(answer, dict) or "result" not in answer:
            raise DeviceError(f"Moonraker at {self.base_url} answered '{what}' without a 'result': {answer!r:.200}")
        return answer["result"]

    def script(self, script: str, *, timeout: float | None = None) -> str:
        """Run G-code (lines separated by ``\\n``); returns once it has completed."""
        return self.request("POST", "/printer/gcode/script", body={"script": script}, timeout=timeout,
                            what=script, firmware=True)

    def query(self, objects: dict, *, timeout: float | None = None) -> dict:
        """``GET /printer/objects/query``; ``objects`` maps object names to attribute lists (or None)."""
        q = "&".join(urllib.parse.quote(k) if not v else f"{urllib.parse.quote(k)}={','.join(v)}"
                     for k, v in objects.items())
        result = self.request("GET", "/printer/objects/query", query=q, timeout=timeout, what=f"query {q}")
        status = result.get("status") if isinstance(result, dict) else None
        if not isinstance(status, dict):
            raise DeviceError(f"Moonraker at {self.base_url}: the object query '{q}' returned no status: "
                              f"{result!r:.200}")
        return status

    def info(self, *, timeout: float | None = None) -> dict:
        """``GET /printer/info``: Klipper's state (``ready``, ``shutdown``, ...) and message."""
        return self.request("GET", "/printer/info", timeout=timeout)

    def emergency_stop(self, *, timeout: float | None = None) -> None:
        """``POST /printer/emergency_stop``: halts Klipper at once."""
        self.request("POST", "/printer/emergency_stop", timeout=timeout, what="emergency stop")


def _error_message(exc: urllib.error.HTTPError) -> str:
    try:
        raw = exc.read()
    except Exception:
        raw = b""
    try:
        d = json.loads(raw)
        err = d.get("error") if isinstance(d, dict) else None
        if isinstance(err, dict) and "message" in err:
            return str(err["message"])
        if isinstance(err, str):
            return err
    except ValueError:
        pass
    text = raw.decode("utf-8", "replace").strip()
    return text[:300] or str(exc.reason)


class MoonrakerController(GcodeMachine):
    """Klipper through Moonraker: the Machine Protocol over HTTP.

    Parameters
    ----------
    base_url : str or MoonrakerTransport
        ``http://host:7125``.
    envelope : Envelope
        The machine's safe limits; every move is checked before it is sent.
    timeout, move_timeout : float
        Time limits of an ordinary request and of ``G1``/``G28``/``M400`` [s].
    outputs : dict, optional
        Klipper ``[output_pin NAME]`` names (``{"laser": "laser", "leds": "leds"}``)
        or ``"M3"`` (needs M3/M5 macros), see :func:`~pkmcal.drivers.controller.parse_outputs`.
    feed, decimals, settle :
        As :class:`~pkmcal.drivers.controller.GcodeController`.
    api_key : str, optional
    connect : bool
        Check that Klipper is ready and run the connect sequence (``G21``,
        ``G90``, outputs off, position query).
    """

    def __init__(self, base_url, *, envelope: Envelope, timeout: float = 10.0, move_timeout: float = 120.0,
                 outputs: dict | None = None, feed: float = 50.0, decimals: int = 3, settle: float = 0.0,
                 api_key: str | None = None, connect: bool = True):
        super().__init__("klipper", envelope, timeout, move_timeout, outputs, feed, decimals, settle)
        self.transport = (base_url if isinstance(base_url, MoonrakerTransport)
                          else MoonrakerTransport(base_url, self.timeout, api_key=api_key))
        self._where = self.transport.base_url
        self._who = f"Klipper (Moonraker at {self._where})"
        self.firmware: str | None = None
        if connect:
            self.connect()

    def connect(self) -> None:
        info = self.transport.info()
        state = str(info.get("state", "")) if isinstance(info, dict) else ""
        if state != "ready":
            message = info.get("state_message", "") if isinstance(info, dict) else info
            raise DeviceError(f"{self._who}: Klipper is not ready (state '{state}'): {message}. Fix the cause "
                              "(FIRMWARE_RESTART after a shutdown), then connect again")
        self.firmware = f"Klipper {info.get('software_version', '')}".strip()
        self._call("G21")
        self._call("G90")
        self._connect_outputs()
        self._position = self.query_position()

    def _run(self, command: str, timeout: float) -> list[str]:
        try:
            self.transport.script(command, timeout=timeout)
        except FirmwareError as exc:
            if exc.halted:
                self._fault = f"Klipper shut down ({exc.firmware_message}); FIRMWARE_RESTART and reconnect"
                self._motion_pending = False
            raise
        return []

    def query_position(self) -> np.ndarray:
        """Klipper's toolhead position (3,) [mm] (the end of the queued moves)."""
        status = self.transport.query({"toolhead": ["position"]})
        try:
            return np.asarray(status["toolhead"]["position"][:3], dtype=float).reshape(3)
        except (KeyError, TypeError, ValueError):
            raise DeviceError(f"{self._who}: no toolhead position in the object query answer {status!r:.200}") from None

    def emergency_stop(self, reason: str = "emergency_stop() called") -> None:
        """``POST /printer/emergency_stop`` and refuse further commands."""
        self._fault = f"emergency stop sent ({reason}); FIRMWARE_RESTART and reconnect"
        self._motion_pending = False
        try:
            self.transport.emergency_stop(timeout=min(self.timeout, 5.0))
        except DeviceError as exc:
            raise DeviceError(f"{self._who}: the emergency stop failed ({exc}); USE THE MACHINE'S HARDWARE STOP "
                              "OR CUT ITS POWER") from None

    def _on_interrupt(self, command: str) -> None:
        pass   # HTTP requests cannot get out of step
