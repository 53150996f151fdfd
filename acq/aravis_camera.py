"""Aravis backend (GigE Vision / USB3 Vision through PyGObject) of the camera protocol.

Devices are opened by id, never by broadcast discovery. Before every open only the one Aravis
interface that can serve the id is enabled (Aravis' interface switches are process-wide):

* an IPv4 address (``"192.168.10.11"``, ``"127.0.0.1"``): GigEVision only; Aravis sends a
  unicast discovery to that address.
* ``"Fake_<n>"``: Aravis' in-process fake camera, the Fake interface only.
* anything else (a USB3 Vision device id or serial): USB3Vision only (a USB bus scan, no
  network traffic). A GigE camera must therefore be given by its address: asking the GigE
  interface for a name or serial makes Aravis broadcast and resolve the name by DNS.

Frame ids are mapped into the lab convention 1..65535 (wrapping, skipping 0, see
:mod:`acq.camera`) by :func:`map_frame_id`. ``grab`` counts buffers that arrive incomplete
(status other than SUCCESS, e.g. missing GVSP packets) and gaps in the ids of the frames it
delivers; :meth:`AravisCamera.statistics` reports both with Aravis' own stream counters.

``gi`` is imported lazily: importing this module never needs PyGObject.
"""

from __future__ import annotations

import ipaddress
import logging
import re
import threading
import time
from typing import Any

import numpy as np

from acq.camera import FRAME_ID_MODULUS, CameraSettings, Frame
from lab.errors import ConfigError, DependencyError, HardwareError

log = logging.getLogger(__name__)

_INSTALL_HINT = (
    "install kinelab[aravis] (pip install 'pygobject<3.51') and the system packages "
    "gir1.2-aravis-0.8 libaravis-0.8-0 (aravis-tools-cli for arv-tool, aravis-tools for the "
    "GigE fake camera; building PyGObject needs libgirepository1.0-dev libcairo2-dev pkg-config)"
)

#: Pixel formats decoded into a (height, width) array, and their numpy dtype.
PIXEL_DTYPES: dict[str, np.dtype] = {
    "Mono8": np.dtype(np.uint8),
    "Mono10": np.dtype("<u2"),
    "Mono12": np.dtype("<u2"),
    "Mono14": np.dtype("<u2"),
    "Mono16": np.dtype("<u2"),
}

_INTERFACES = ("Fake", "USB3Vision", "GigEVision")
_TRIGGER_LINE = re.compile(r"^Line\d+$")
_OPEN_LOCK = threading.Lock()
_aravis_modules: tuple[Any, Any] | None = None


def load_aravis() -> tuple[Any, Any]:
    """Import ``Aravis`` and ``GLib`` from ``gi.repository`` (once, lazily).

    Returns
    -------
    tuple
        ``(Aravis, GLib)`` modules.

    Raises
    ------
    DependencyError
        PyGObject or the Aravis 0.8 typelib is not installed.
    """
    global _aravis_modules
    if _aravis_modules is None:
        try:
            import gi

            gi.require_version("Aravis", "0.8")
            from gi.repository import Aravis, GLib
        except (ImportError, ValueError) as exc:
            raise DependencyError(f"the Aravis camera backend is unavailable ({exc}); {_INSTALL_HINT}") from exc
        _aravis_modules = (Aravis, GLib)
    return _aravis_modules


def map_frame_id(raw_id: int) -> int:
    """Map a device block id onto the lab's 16-bit convention (1..65535, never 0).

    GigE Vision block ids already are 1..65535 and map to themselves; 64-bit ids (USB3 Vision,
    GigE extended ids) count on, so ``65536 -> 1`` and ``0 -> 65535`` keep consecutive raw ids
    consecutive under :func:`acq.camera.next_frame_id`.
    """
    return (int(raw_id) - 1) % FRAME_ID_MODULUS + 1


def interface_for(device_id: str) -> str:
    """The one Aravis interface that may be asked to open ``device_id`` without broadcasting."""
    try:
        if ipaddress.ip_address(device_id).version == 4:
            return "GigEVision"
    except ValueError:
        pass
    if device_id.startswith("Fake"):
        return "Fake"
    return "USB3Vision"


def _open_arv_camera(name: str, device_id: str) -> Any:
    """Open ``device_id`` with only its interface enabled; HardwareError if absent."""
    aravis, glib = load_aravis()
    interface = interface_for(device_id)
    with _OPEN_LOCK:
        for other in _INTERFACES:
            if other == interface:
                aravis.enable_interface(other)
            else:
                aravis.disable_interface(other)
        log.debug("camera %s: opening %s on the %s interface only", name, device_id, interface)
        try:
            return aravis.Camera.new(device_id)
        except glib.Error as exc:
            hint = ""
            if interface == "USB3Vision":
                hint = " (GigE cameras must be given by IPv4 address, never by name or serial)"
            raise HardwareError(
                f"camera {name!r}: Aravis device {device_id!r} not found on the {interface} "
                f"interface ({exc.message}); opened by id only, no discovery broadcast{hint}"
            ) from exc


class AravisCamera:
    """A GenICam camera through Aravis, implementing :class:`acq.camera.Camera`.

    Parameters
    ----------
    name
        The camera's name in the rig (used in every error message and log line).
    device_id
        IPv4 address (GigE), ``"Fake_1"`` (in-process fake) or USB3 Vision device id/serial.
    n_buffers
        Stream buffers pre-allocated by ``start`` (16-64 is sensible).
    """

    def __init__(self, name: str, device_id: str, *, n_buffers: int = 32) -> None:
        if n_buffers < 2:
            raise ConfigError(f"camera {name!r}: n_buffers must be >= 2, got {n_buffers}")
        self.name = name
        self.device_id = device_id
        self.n_buffers = n_buffers
        self._camera: Any = None
        self._stream: Any = None
        self._settings: CameraSettings | None = None
        self._dtype: np.dtype | None = None
        self._final_stream_stats: dict[str, float] = {}
        self._reset_counters()

    def _reset_counters(self) -> None:
        self._delivered = 0
        self._incomplete = 0
        self._id_gaps = 0
        self._out_of_order = 0
        self._last_id: int | None = None

    # -- device ------------------------------------------------------------------------------

    @property
    def arv_camera(self) -> Any:
        """The underlying ``Aravis.Camera`` (after ``open``), e.g. for the fake's trigger rate."""
        return self._require_open()

    def _require_open(self) -> Any:
        if self._camera is None:
            raise HardwareError(f"camera {self.name!r} ({self.device_id}) is not open")
        return self._camera

    def open(self) -> None:
        """Connect to the device by id (no discovery broadcast); a no-op if already open."""
        if self._camera is None:
            self._camera = _open_arv_camera(self.name, self.device_id)
            log.info("camera %s: opened %s", self.name, self.device_info)

    @property
    def device_info(self) -> dict[str, str]:
        """Vendor, model, serial, firmware, device id and protocol, for the session record."""
        cam = self._require_open()
        _, glib = load_aravis()

        def read(getter: Any, *features: str) -> str:
            try:
                value = getter() if getter is not None else None
            except glib.Error:
                value = None
            for feature in features:
                if value:
                    break
                try:
                    if cam.is_feature_available(feature):
                        value = cam.get_string(feature)
                except glib.Error:
                    value = None
            return str(value or "")

        protocol = "GigEVision" if cam.is_gv_device() else "USB3Vision" if cam.is_uv_device() else "Fake"
        return {
            "vendor": read(cam.get_vendor_name, "DeviceVendorName"),
            "model": read(cam.get_model_name, "DeviceModelName"),
            "serial": read(cam.get_device_serial_number, "DeviceSerialNumber", "DeviceID"),
            "firmware": read(None, "DeviceFirmwareVersion", "DeviceVersion"),
            "device_id": read(cam.get_device_id, "DeviceID") or self.device_id,
            "protocol": protocol,
            "opened_as": self.device_id,
        }

    # -- configuration -----------------------------------------------------------------------

    def _fail(self, feature: str, value: object, why: str) -> HardwareError:
        return HardwareError(f"camera {self.name!r} ({self.device_id}): cannot set {feature} = {value!r}: {why}")

    def _set_enum(self, feature: str, value: str) -> None:
        cam = self._camera
        _, glib = load_aravis()
        try:
            if not cam.is_feature_available(feature):
                raise self._fail(feature, value, "the device has no such feature")
            entries = list(cam.dup_available_enumerations_as_strings(feature) or [])
            if value not in entries:
                raise self._fail(feature, value, f"not offered by the device (available: {entries})")
            cam.set_string(feature, value)
        except glib.Error as exc:
            raise self._fail(feature, value, exc.message) from exc

    def _set_bounded(self, feature: str, value: float, bounds: Any, setter: Any) -> None:
        _, glib = load_aravis()
        if not (bounds.min <= value <= bounds.max):
            raise self._fail(feature, value, f"outside the device range {bounds.min}..{bounds.max}")
        try:
            setter(value)
        except glib.Error as exc:
            raise self._fail(feature, value, exc.message) from exc

    def configure(self, settings: CameraSettings) -> None:
        """Apply size (px), pixel format, exposure (us), gain (dB) and trigger.

        ``trigger_line`` is ``"LineN"`` (hardware trigger on FrameStart), ``"Software"`` or
        ``"FreeRun"`` (TriggerMode Off). Anything the device lacks raises HardwareError naming
        the camera, the feature and the value.
        """
        cam = self._require_open()
        if self._stream is not None:
            raise HardwareError(f"camera {self.name!r}: configure() while acquiring; stop() first")
        aravis, glib = load_aravis()
        trigger = settings.trigger_line
        if trigger not in ("Software", "FreeRun") and not _TRIGGER_LINE.match(trigger):
            raise ConfigError(
                f"camera {self.name!r}: trigger_line must be 'LineN', 'Software' or 'FreeRun', got {trigger!r}"
            )
        fmt = settings.pixel_format
        try:
            available = list(cam.dup_available_pixel_formats_as_strings() or [])
        except glib.Error as exc:
            raise self._fail("PixelFormat", fmt, exc.message) from exc
        if fmt not in available:
            raise self._fail("PixelFormat", fmt, f"not offered by the device (available: {available})")
        if fmt not in PIXEL_DTYPES:
            raise self._fail("PixelFormat", fmt, f"kinelab decodes only {sorted(PIXEL_DTYPES)}")
        try:
            cam.set_pixel_format_from_string(fmt)
        except glib.Error as exc:
            raise self._fail("PixelFormat", fmt, exc.message) from exc

        try:
            wb, hb = cam.get_width_bounds(), cam.get_height_bounds()
            winc, hinc = cam.get_width_increment(), cam.get_height_increment()
        except glib.Error as exc:
            raise self._fail("Width/Height", (settings.width, settings.height), exc.message) from exc
        for feature, value, bounds, inc in (("Width", settings.width, wb, winc), ("Height", settings.height, hb, hinc)):
            if not (bounds.min <= value <= bounds.max) or (inc > 1 and (value - bounds.min) % inc):
                raise self._fail(feature, value, f"device allows {bounds.min}..{bounds.max} in steps of {inc}")
        try:
            if cam.is_region_offset_available():
                cam.set_region(0, 0, settings.width, settings.height)
            else:
                cam.set_integer("Width", settings.width)
                cam.set_integer("Height", settings.height)
            region = cam.get_region()
        except glib.Error as exc:
            raise self._fail("Width/Height", (settings.width, settings.height), exc.message) from exc
        if (region.width, region.height) != (settings.width, settings.height):
            raise self._fail("Width/Height", (settings.width, settings.height), f"device kept {region.width}x{region.height}")

        try:
            if not cam.is_exposure_time_available():
                raise self._fail("ExposureTime", settings.exposure_us, "the device has no exposure control")
            if cam.is_exposure_auto_available():
                cam.set_exposure_time_auto(aravis.Auto.OFF)
            bounds = cam.get_exposure_time_bounds()
        except glib.Error as exc:
            raise self._fail("ExposureTime", settings.exposure_us, exc.message) from exc
        self._set_bounded("ExposureTime", settings.exposure_us, bounds, cam.set_exposure_time)

        try:
            has_gain = cam.is_gain_available()
            if has_gain and cam.is_gain_auto_available():
                cam.set_gain_auto(aravis.Auto.OFF)
            gain_bounds = cam.get_gain_bounds() if has_gain else None
        except glib.Error as exc:
            raise self._fail("Gain", settings.gain_db, exc.message) from exc
        if gain_bounds is not None:
            self._set_bounded("Gain", settings.gain_db, gain_bounds, cam.set_gain)
        elif settings.gain_db != 0:
            raise self._fail("Gain", settings.gain_db, "the device has no gain control")

        self._configure_trigger(trigger)
        try:
            cam.set_acquisition_mode(aravis.AcquisitionMode.CONTINUOUS)
        except glib.Error as exc:
            raise self._fail("AcquisitionMode", "Continuous", exc.message) from exc
        self._settings = settings
        self._dtype = PIXEL_DTYPES[fmt]
        log.info("camera %s: configured %s", self.name, settings)

    def _configure_trigger(self, trigger: str) -> None:
        cam = self._camera
        _, glib = load_aravis()
        try:
            has_selector = cam.is_feature_available("TriggerSelector")
            if has_selector:
                cam.clear_triggers()  # TriggerMode Off on every selector
        except glib.Error as exc:
            raise self._fail("TriggerMode", "Off", exc.message) from exc
        if has_selector:
            self._set_enum("TriggerSelector", "FrameStart")
        if trigger == "FreeRun":
            self._set_enum("TriggerMode", "Off")
            return
        self._set_enum("TriggerMode", "On")
        self._set_enum("TriggerSource", trigger)

    # -- acquisition -------------------------------------------------------------------------

    def start(self) -> None:
        """Create the stream, pre-allocate ``n_buffers`` buffers and start acquisition."""
        cam = self._require_open()
        if self._settings is None:
            raise HardwareError(f"camera {self.name!r}: start() before configure()")
        if self._stream is not None:
            return
        aravis, glib = load_aravis()
        try:
            stream = cam.create_stream(None, None)
            if stream is None:
                raise HardwareError(f"camera {self.name!r} ({self.device_id}): Aravis could not create a stream")
            payload = cam.get_payload()
            for _ in range(self.n_buffers):
                stream.push_buffer(aravis.Buffer.new_allocate(payload))
            self._reset_counters()
            self._final_stream_stats = {}
            self._stream = stream
            cam.start_acquisition()
        except glib.Error as exc:
            self._stream = None
            raise HardwareError(f"camera {self.name!r} ({self.device_id}): cannot start acquisition: {exc.message}") from exc
        log.info("camera %s: acquiring, %d buffers of %d bytes", self.name, self.n_buffers, payload)

    def grab(self, timeout_s: float) -> Frame | None:
        """The next complete frame, or ``None`` if none completed within ``timeout_s`` (s).

        Incomplete buffers are counted (``statistics()['incomplete_frames']``), recycled and
        skipped; their ids are not trusted (Aravis can leave a stale id in a buffer whose
        leader packet was lost).

        Returns
        -------
        Frame or None
            ``image`` is (height, width) uint8 (Mono8) or uint16 (Mono10..16), read-only.
        """
        if self._stream is None:
            raise HardwareError(f"camera {self.name!r}: grab() before start()")
        aravis, _ = load_aravis()
        deadline = time.monotonic() + max(timeout_s, 0.0)
        while True:
            remaining_us = int(max(deadline - time.monotonic(), 0.0) * 1e6)
            buffer = self._stream.timeout_pop_buffer(max(remaining_us, 1))
            if buffer is None:
                return None
            host_ns = time.monotonic_ns()
            try:
                frame = self._decode(aravis, buffer, host_ns)
            finally:
                self._stream.push_buffer(buffer)
            if frame is not None:
                return frame
            if time.monotonic() >= deadline:
                return None

    def _decode(self, aravis: Any, buffer: Any, host_ns: int) -> Frame | None:
        status = buffer.get_status()
        if status != aravis.BufferStatus.SUCCESS:
            self._incomplete += 1
            log.debug("camera %s: incomplete buffer (%s)", self.name, status.value_nick)
            return None
        height, width = buffer.get_image_height(), buffer.get_image_width()
        dtype = self._dtype or np.dtype(np.uint8)
        data = buffer.get_image_data()
        if data is None or len(data) < width * height * dtype.itemsize:
            self._incomplete += 1
            log.warning("camera %s: short image (%s bytes for %dx%d)", self.name, len(data or b""), width, height)
            return None
        image = np.frombuffer(data, dtype=dtype, count=width * height).reshape(height, width)
        frame_id = map_frame_id(buffer.get_frame_id())
        if self._last_id is not None:
            step = (frame_id - self._last_id) % FRAME_ID_MODULUS
            if step == 0 or step > FRAME_ID_MODULUS // 2:
                self._out_of_order += 1
            else:
                self._id_gaps += step - 1
        self._last_id = frame_id
        self._delivered += 1
        return Frame(
            frame_id=frame_id,
            camera_timestamp_ns=int(buffer.get_timestamp()),
            host_monotonic_ns=host_ns,
            image=image,
        )

    def software_trigger(self) -> None:
        """Fire one software trigger (the camera must be configured with ``"Software"``)."""
        cam = self._require_open()
        if self._settings is None or self._settings.trigger_line != "Software":
            raise HardwareError(f"camera {self.name!r}: software_trigger() needs trigger_line 'Software'")
        _, glib = load_aravis()
        try:
            cam.software_trigger()
        except glib.Error as exc:
            raise HardwareError(f"camera {self.name!r}: software trigger failed: {exc.message}") from exc

    def _stream_infos(self) -> dict[str, float]:
        stream = self._stream
        if stream is None:
            return dict(self._final_stream_stats)
        _, glib = load_aravis()
        infos: dict[str, float] = {}
        try:
            for i in range(stream.get_n_infos()):
                name = stream.get_info_name(i)
                if stream.get_info_type(i).name == "gdouble":
                    infos[name] = stream.get_info_double(i)
                else:
                    infos[name] = int(stream.get_info_uint64(i))
        except (glib.Error, AttributeError):
            stats = stream.get_statistics()
            infos = {k: int(v) for k, v in zip(("n_completed_buffers", "n_failures", "n_underruns"), stats)}
        return infos

    def statistics(self) -> dict[str, float]:
        """Loss counters of the current (or last) acquisition.

        Returns
        -------
        dict
            ``delivered_frames``, ``incomplete_frames`` (non-SUCCESS buffers grabbed),
            ``id_gap_frames`` (ids skipped between delivered frames, wrap-aware),
            ``out_of_order_frames``, and Aravis' stream infos: ``n_completed_buffers``,
            ``n_failures``, ``n_underruns`` and, for GigE, ``n_missing_frames``,
            ``n_missing_packets``, ``n_resent_packets``, ... .
        """
        out: dict[str, float] = {
            "delivered_frames": self._delivered,
            "incomplete_frames": self._incomplete,
            "id_gap_frames": self._id_gaps,
            "out_of_order_frames": self._out_of_order,
        }
        out.update(self._stream_infos())
        return out

    def stop(self) -> None:
        """Stop acquisition and release the stream (idempotent)."""
        if self._stream is None:
            return
        _, glib = load_aravis()
        self._final_stream_stats = self._stream_infos()
        try:
            if self._camera is not None:
                self._camera.stop_acquisition()
        except glib.Error as exc:
            log.warning("camera %s: stop_acquisition failed: %s", self.name, exc.message)
        finally:
            self._stream = None
        log.info("camera %s: stopped, %s", self.name, self.statistics())

    def close(self) -> None:
        """Stop if needed and release the device (idempotent)."""
        self.stop()
        if self._camera is not None:
            self._camera = None
            log.info("camera %s: closed", self.name)


def probe_aravis(device_id: str, name: str | None = None) -> dict[str, str]:
    """Open ``device_id`` (by id, no discovery), read its identity and close it.

    Returns
    -------
    dict
        ``vendor``, ``model``, ``serial``, ``firmware``, ``device_id``, ``protocol``,
        ``opened_as``.

    Raises
    ------
    HardwareError
        The device does not answer on the interface its id designates.
    DependencyError
        PyGObject / Aravis are not installed.
    """
    camera = AravisCamera(name or device_id, device_id)
    try:
        camera.open()
        return camera.device_info
    finally:
        camera.close()
