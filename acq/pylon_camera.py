"""Basler cameras through pypylon, and pylon's camera emulator as a recorded-fixture camera.

pypylon is an optional extra (``kinelab[basler]``) and is imported only when a camera is
opened; importing this module never needs it.

Conventions
-----------
Opening
    Never by broadcast discovery (network safety). Only one transport layer is asked:
    ``device_class`` ``"BaslerUsb"`` (the default) searches the USB bus for the serial,
    ``"BaslerCamEmu"`` only the emulator; ``"BaslerGigE"`` does not enumerate at all (GigE
    Vision discovery broadcasts on every interface): the id must then be the camera's IPv4
    address, and the device is created directly from that address (untested without a GigE
    camera). :func:`transport_for` picks the class from a rig id. The emulator path opens no
    socket (checked with strace).
Trigger lines
    Rig ``trigger_line`` values are taken literally as the camera's GenICam line names.
    Basler numbers its lines from ``Line1`` (``Line1`` is the opto-isolated input of the ace),
    so ``"Line1"`` selects Basler ``Line1`` and ``"Line0"`` is refused with the lines the
    camera has. ``"Software"`` selects software triggers, ``"FreeRun"`` switches the
    FrameStart trigger off.
Frame ids
    ``frame_id = block_id % 65535 + 1`` (:func:`acq.camera.next_frame_id` of the block id).
    USB3 Vision and the emulator count block ids from 0 per ``StartGrabbing``, so the first
    frame is 1; GigE Vision 1.x ids (1..65535, skipping 0) shift by one and stay consecutive
    across their wrap. Gaps between successive ids are counted as ``missing_ids``.
Timestamps
    ``GetTimeStamp()`` ticks are converted to ns with ``GevTimestampTickFrequency`` where the
    camera has it (GigE), else taken as ns (USB3). The emulator's timestamps are 0: then the
    host's ``time.monotonic_ns()`` is used and ``info()["timestamp_source"]`` is ``"host"``.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from acq.camera import CameraSettings, Frame, next_frame_id
from lab.errors import DependencyError, HardwareError

logger = logging.getLogger(__name__)

#: pylon's device class of the camera emulator (``PYLON_CAMEMU=N`` cameras).
EMULATOR_DEVICE_CLASS = "BaslerCamEmu"
#: Grab strategies this backend offers (pylon's ``GrabStrategy_<name>``).
GRAB_STRATEGIES = ("OneByOne", "LatestImageOnly")
_BLOCK_ID_UNAVAILABLE = 2**64 - 1


def _import_pylon() -> tuple[Any, Any]:
    """pypylon's ``pylon`` and ``genicam`` modules, or DependencyError when missing."""
    try:
        from pypylon import genicam, pylon
    except ImportError as exc:
        raise DependencyError(
            "Basler cameras need pypylon, which is not installed: install kinelab[basler] "
            f"(pip install pypylon) ({exc})") from exc
    return pylon, genicam


def _serials(devices: Any) -> list[str]:
    return sorted(d.GetSerialNumber() for d in devices)


#: The transport layers this backend asks (one at a time, never all: see "Opening").
USB_DEVICE_CLASS = "BaslerUsb"
GIGE_DEVICE_CLASS = "BaslerGigE"


def transport_for(device_id: str) -> str:
    """The pylon device class for a rig camera id: an IPv4 address is GigE, anything else USB."""
    import ipaddress

    try:
        ipaddress.IPv4Address(device_id)
    except ValueError:
        return USB_DEVICE_CLASS
    return GIGE_DEVICE_CLASS


def _open_gige_by_address(pylon: Any, genicam: Any, what: str, address: str) -> Any:
    """Open a GigE camera from its IPv4 address without discovery."""
    if transport_for(address) != GIGE_DEVICE_CLASS:
        raise HardwareError(f"{what}: a GigE camera is opened by its IPv4 address (no broadcast "
                            f"discovery), got {address!r}")
    info = pylon.DeviceInfo()
    info.SetDeviceClass(GIGE_DEVICE_CLASS)
    info.SetIpAddress(address)
    try:
        camera = pylon.InstantCamera(pylon.TlFactory.GetInstance().CreateDevice(info))
        camera.Open()
    except genicam.GenericException as exc:
        raise HardwareError(f"{what}: no GigE camera answers at {address}: {exc}") from exc
    return camera


def _open_device(pylon: Any, genicam: Any, what: str, serial: str,
                 device_class: str | None) -> tuple[Any, Any]:
    """An opened InstantCamera for ``serial`` and the transport layer it came from (or None).

    Raises HardwareError naming ``what`` and the serials that are available.
    """
    factory = pylon.TlFactory.GetInstance()
    device_class = device_class or USB_DEVICE_CLASS
    if device_class == GIGE_DEVICE_CLASS:
        return _open_gige_by_address(pylon, genicam, what, serial), None
    tl = factory.CreateTl(device_class)
    if tl is None:
        raise HardwareError(f"{what}: pylon has no transport layer {device_class!r}")
    source = tl  # never the factory: it would ask every transport, GigE discovery included
    try:
        devices = source.EnumerateDevices()
        matches = [d for d in devices if d.GetSerialNumber() == serial]
        if not matches:
            raise HardwareError(
                f"{what}: no camera with serial {serial!r} on {device_class}"
                f"; available serials: {', '.join(_serials(devices)) or 'none'}")
        camera = pylon.InstantCamera(source.CreateDevice(matches[0]))
        camera.Open()
    except (HardwareError, genicam.GenericException) as exc:
        if tl is not None:
            factory.ReleaseTl(tl)
        if isinstance(exc, HardwareError):
            raise
        raise HardwareError(f"{what} cannot be opened: {exc}") from exc
    return camera, tl


def probe_pylon(serial: str, *, device_class: str | None = None) -> dict[str, str]:
    """Open a Basler camera by serial, read who it is, and close it (for ``lab rig check``).

    Parameters
    ----------
    serial
        The camera's serial number.
    device_class
        The one transport layer asked (None: ``"BaslerUsb"``; see the module notes: never
        broadcast discovery).

    Returns
    -------
    dict
        vendor, model, serial, firmware, device_class.

    Raises
    ------
    HardwareError
        No camera with that serial (the message lists the available ones), or it cannot open.
    DependencyError
        pypylon is not installed.
    """
    pylon, genicam = _import_pylon()
    camera, tl = _open_device(pylon, genicam, "pylon probe", serial, device_class)
    try:
        info, nodes = camera.GetDeviceInfo(), camera.GetNodeMap()
        firmware = next((n.ToString() for n in map(nodes.GetNode, ("DeviceFirmwareVersion",
                         "DeviceVersion")) if n is not None and genicam.IsReadable(n)), "")
        return {"vendor": info.GetVendorName(), "model": info.GetModelName(),
                "serial": info.GetSerialNumber(), "firmware": firmware,
                "device_class": info.GetDeviceClass()}
    finally:
        camera.Close()
        camera.DestroyDevice()
        if tl is not None:
            pylon.TlFactory.GetInstance().ReleaseTl(tl)


class PylonCamera:
    """A Basler camera (or a pylon emulator camera) behind the :class:`acq.camera.Camera` protocol.

    Parameters
    ----------
    name
        The camera's name in the rig (used in every error message).
    serial
        Serial number to open.
    max_buffers
        pylon's ``MaxNumBuffer``: frames that can wait between the camera and ``grab``.
    device_class
        The one pylon transport layer asked: ``"BaslerUsb"`` (None: the default),
        ``"BaslerCamEmu"``, or ``"BaslerGigE"`` with ``serial`` an IPv4 address (no discovery).
    image_folder
        Emulator only: serve the images in this folder (``ImageFileMode``) instead of test
        patterns, in file-name order, cycling. Their size must match the configured size.
    grab_strategy
        "OneByOne" (every frame, in order; the default) or "LatestImageOnly" (older frames
        are dropped and counted as skipped).
    """

    def __init__(self, name: str, serial: str, *, max_buffers: int = 32,
                 device_class: str | None = None, image_folder: str | None = None,
                 grab_strategy: str = "OneByOne") -> None:
        if max_buffers < 1:
            raise ValueError(f"max_buffers must be at least 1, got {max_buffers}")
        if grab_strategy not in GRAB_STRATEGIES:
            raise ValueError(f"grab_strategy must be one of {GRAB_STRATEGIES}, got "
                             f"{grab_strategy!r}")
        self.name = name
        self.serial = serial
        self.max_buffers = max_buffers
        self.device_class = device_class
        self.image_folder = image_folder
        self.grab_strategy = grab_strategy
        self.settings: CameraSettings | None = None
        self._pylon: Any = None
        self._genicam: Any = None
        self._camera: Any = None
        self._tl: Any = None
        self._info: dict[str, str] = {}
        self._tick_hz: int | None = None
        self._timestamp_source = "camera"
        self._last_id: int | None = None
        self._last_block: int | None = None
        self._stats = {"grabbed": 0, "failed": 0, "skipped": 0, "missing_ids": 0}

    def _what(self) -> str:
        return f"camera {self.name!r} (serial {self.serial!r})"

    def _require(self, grabbing: bool = False) -> Any:
        if self._camera is None:
            raise HardwareError(f"{self._what()} is not open")
        if grabbing and not self._camera.IsGrabbing():
            raise HardwareError(f"{self._what()} is not grabbing (call start() first)")
        return self._camera

    # -- lifecycle -----------------------------------------------------------------------

    def open(self) -> None:
        """Find the camera by serial and open it; a second call does nothing.

        Raises
        ------
        HardwareError
            No camera with that serial (the message lists the available serials).
        DependencyError
            pypylon is not installed.
        """
        if self._camera is not None:
            return
        self._pylon, self._genicam = _import_pylon()
        camera, self._tl = _open_device(self._pylon, self._genicam, self._what(), self.serial,
                                        self.device_class)
        self._camera = camera
        info = camera.GetDeviceInfo()
        self._info = {"vendor": info.GetVendorName(), "model": info.GetModelName(),
                      "serial": info.GetSerialNumber(), "device_class": info.GetDeviceClass()}
        tick = self._node("GevTimestampTickFrequency")
        self._tick_hz = int(tick.GetValue()) if tick is not None else None
        emulated = self._info["device_class"] == EMULATOR_DEVICE_CLASS
        self._timestamp_source = "host" if emulated else "camera"
        if self.image_folder is not None:
            try:
                if not emulated:
                    raise HardwareError(f"{self._what()}: image_folder needs the pylon emulator "
                                        f"({EMULATOR_DEVICE_CLASS}), got "
                                        f"{self._info['device_class']}")
                self._set_enum("TestImageSelector", "Off")
                self._set_value("ImageFilename", str(self.image_folder))
                self._set_enum("ImageFileMode", "On")
            except HardwareError:
                self.close()
                raise
        logger.info("opened %s: %s %s (%s)", self._what(), self._info["vendor"],
                    self._info["model"], self._info["device_class"])

    def configure(self, settings: CameraSettings) -> None:
        """Apply pixel format, size, exposure (us), gain (dB) and trigger; stops grabbing first.

        Auto exposure/gain are switched off and offsets set to 0. A format the camera has only
        under its pre-SFNC-2 name is mapped (``RGB8`` -> ``RGB8Packed``). Exposure uses
        ``ExposureTime`` or ``ExposureTimeAbs``; gain ``Gain`` or ``GainAbs`` (dB), and a
        camera with only ``GainRaw`` accepts 0 dB alone (its minimum).

        Raises
        ------
        HardwareError
            A feature the camera lacks, or a value it does not allow (the message names the
            camera, the feature, the value and what is allowed).
        """
        self._require()
        self.stop()
        self._set_off("ExposureAuto")
        self._set_off("GainAuto")
        self._set_enum("PixelFormat", self._pixel_format(settings.pixel_format))
        for offset in ("OffsetX", "OffsetY"):
            if self._node(offset, writable=True) is not None:
                self._set_value(offset, 0)
        self._set_value("Width", settings.width)
        self._set_value("Height", settings.height)
        self._set_value(self._first("ExposureTime", "ExposureTimeAbs"), settings.exposure_us)
        gain = self._first("Gain", "GainAbs", "GainRaw")
        if gain != "GainRaw":
            self._set_value(gain, settings.gain_db)
        elif settings.gain_db == 0:
            raw = self._node("GainRaw")
            self._set_value("GainRaw", raw.GetMin())
            logger.info("%s has only GainRaw; 0 dB set as its minimum", self._what())
        else:
            raise HardwareError(f"{self._what()}: Gain cannot be {settings.gain_db} dB; the "
                                "camera has only GainRaw (device units), so only 0 dB is allowed")
        self._set_enum("TriggerSelector", "FrameStart")
        if settings.trigger_line == "FreeRun":
            self._set_enum("TriggerMode", "Off")
        else:
            self._set_enum("TriggerMode", "On")
            self._set_enum("TriggerSource", settings.trigger_line)
        self.settings = settings
        logger.info("configured %s: %s", self._what(), settings)

    def start(self) -> None:
        """Start grabbing (``MaxNumBuffer`` buffers, the chosen grab strategy)."""
        camera = self._require()
        if camera.IsGrabbing():
            return
        try:  # an InstantCamera parameter, not a device feature
            camera.MaxNumBuffer.SetValue(self.max_buffers)
        except self._genicam.GenericException as exc:
            raise HardwareError(f"{self._what()}: MaxNumBuffer cannot be {self.max_buffers}: "
                                f"{exc}") from exc
        self._last_id = self._last_block = None
        try:
            camera.StartGrabbing(getattr(self._pylon, f"GrabStrategy_{self.grab_strategy}"))
        except self._genicam.GenericException as exc:
            raise HardwareError(f"{self._what()} cannot start grabbing: {exc}") from exc

    def grab(self, timeout_s: float) -> Frame | None:
        """The next successfully grabbed frame, or None when none came within ``timeout_s``.

        Failed grabs are counted (``statistics()["failed"]``), logged and passed over.

        Returns
        -------
        Frame or None
            ``image`` is a (height, width) array (uint8 for 8-bit formats, uint16 for 10-16
            bit, (height, width, 3) for RGB), a copy owned by the caller.
        """
        camera = self._require(grabbing=True)
        deadline = time.monotonic() + max(timeout_s, 0.0)
        while True:
            wait_ms = max(0, round((deadline - time.monotonic()) * 1000))
            result = camera.RetrieveResult(wait_ms, self._pylon.TimeoutHandling_Return)
            host_ns = time.monotonic_ns()
            if result is None or not result.IsValid():
                return None
            try:
                frame = self._frame_from_result(result, host_ns)
            finally:
                result.Release()
            if frame is not None:
                return frame
            if time.monotonic() >= deadline:
                return None

    def _frame_from_result(self, result: Any, host_ns: int) -> Frame | None:
        """Turn one grab result into a Frame (None for a failed grab) and update the counts."""
        skipped = int(result.GetNumberOfSkippedImages())
        self._stats["skipped"] += skipped
        if not result.GrabSucceeded():
            self._stats["failed"] += 1
            logger.warning("%s: grab failed (error %s: %s)", self._what(),
                           result.GetErrorCode(), result.GetErrorDescription())
            return None
        block = int(result.GetBlockID())
        if block == _BLOCK_ID_UNAVAILABLE:  # no block id: count on from the previous frame
            block = 0 if self._last_block is None else self._last_block + 1 + skipped
        frame_id = next_frame_id(block)
        if self._last_id is not None:
            self._stats["missing_ids"] += (frame_id - self._last_id - 1) % 65535
        self._last_id, self._last_block = frame_id, block
        ticks = int(result.GetTimeStamp())
        if ticks == 0 and self._timestamp_source == "camera":
            logger.warning("%s reports timestamp 0: using host time", self._what())
            self._timestamp_source = "host"
        if self._timestamp_source == "host":
            camera_ns = host_ns
        elif self._tick_hz:
            camera_ns = ticks * 1_000_000_000 // self._tick_hz
        else:
            camera_ns = ticks
        image = np.array(result.GetArray(), copy=True)
        self._stats["grabbed"] += 1
        return Frame(frame_id=frame_id, camera_timestamp_ns=camera_ns,
                     host_monotonic_ns=host_ns, image=image)

    def software_trigger(self, timeout_s: float = 1.0) -> None:
        """Fire one software trigger once the camera is ready for one.

        Raises
        ------
        HardwareError
            Not grabbing, not configured for "Software" triggers, or not ready within
            ``timeout_s``.
        """
        camera = self._require(grabbing=True)
        if self.settings is None or self.settings.trigger_line != "Software":
            line = None if self.settings is None else self.settings.trigger_line
            raise HardwareError(f"{self._what()} is not configured for software triggers "
                                f"(trigger_line is {line!r})")
        ready = camera.WaitForFrameTriggerReady(round(timeout_s * 1000),
                                                self._pylon.TimeoutHandling_Return)
        if not ready:
            raise HardwareError(f"{self._what()} was not ready for a trigger within "
                                f"{timeout_s} s (all {self.max_buffers} buffers full?)")
        camera.ExecuteSoftwareTrigger()

    def stop(self) -> None:
        """Stop grabbing; does nothing when not grabbing or not open."""
        if self._camera is not None and self._camera.IsGrabbing():
            self._camera.StopGrabbing()
            logger.info("stopped %s: %s", self._what(), self._stats)

    def close(self) -> None:
        """Stop and release the device; does nothing when already closed."""
        if self._camera is None:
            return
        self.stop()
        try:
            self._camera.Close()
            self._camera.DestroyDevice()
        finally:
            self._camera = None
            if self._tl is not None:
                self._pylon.TlFactory.GetInstance().ReleaseTl(self._tl)
                self._tl = None

    def statistics(self) -> dict[str, int]:
        """Counts since construction: grabbed, failed, skipped, missing_ids.

        ``skipped`` sums ``GetNumberOfSkippedImages`` (frames the grab strategy dropped);
        ``missing_ids`` sums the gaps between successive frame ids, which includes skipped
        frames and any the camera or transport lost.
        """
        return dict(self._stats)

    def info(self) -> dict[str, str]:
        """vendor, model, serial, device_class and timestamp_source ("camera" or "host")."""
        return {"vendor": self._info.get("vendor", ""), "model": self._info.get("model", ""),
                "serial": self._info.get("serial", self.serial),
                "device_class": self._info.get("device_class", self.device_class or ""),
                "timestamp_source": self._timestamp_source}

    # -- features ------------------------------------------------------------------------

    def _node(self, name: str, writable: bool = False) -> Any:
        """Feature ``name`` if the camera has it (and it is writable when asked), else None."""
        node = self._camera.GetNodeMap().GetNode(name)
        if node is None or not self._genicam.IsAvailable(node):
            return None
        if writable and not self._genicam.IsWritable(node):
            return None
        return node

    def _first(self, *names: str) -> str:
        """The first of ``names`` the camera has writable, else HardwareError."""
        for name in names:
            if self._node(name, writable=True) is not None:
                return name
        raise HardwareError(f"{self._what()} has none of the features {', '.join(names)}")

    def _pixel_format(self, wanted: str) -> str:
        """``wanted``, or its pre-SFNC-2 ``...Packed`` name (RGB8 -> RGB8Packed) if only that."""
        node = self._node("PixelFormat")
        allowed = node.GetSymbolics() if node is not None else ()
        if wanted not in allowed and f"{wanted}Packed" in allowed:
            return f"{wanted}Packed"
        return wanted

    def _set_off(self, name: str) -> None:
        node = self._node(name, writable=True)
        if node is not None and "Off" in node.GetSymbolics():
            node.SetValue("Off")

    def _set_enum(self, name: str, value: str) -> None:
        node = self._node(name)
        if node is None:
            raise HardwareError(f"{self._what()} has no feature {name} (wanted {value!r})")
        allowed = tuple(node.GetSymbolics())
        if value not in allowed:
            raise HardwareError(f"{self._what()}: {name} cannot be {value!r}; the camera "
                                f"allows {', '.join(allowed)}")
        self._set_value(name, value)

    def _set_value(self, name: str, value: Any) -> None:
        node = self._node(name)
        if node is None:
            raise HardwareError(f"{self._what()} has no feature {name} (wanted {value!r})")
        if not self._genicam.IsWritable(node):
            raise HardwareError(f"{self._what()}: {name} is not writable now (wanted {value!r})")
        if hasattr(node, "GetMin") and not isinstance(value, str):
            low, high = node.GetMin(), node.GetMax()
            step = node.GetInc() if isinstance(value, int) and hasattr(node, "GetInc") else 1
            if not low <= value <= high or (isinstance(value, int) and (value - low) % step):
                steps = f" in steps of {step}" if step != 1 else ""
                raise HardwareError(f"{self._what()}: {name} cannot be {value}; the camera "
                                    f"allows {low}..{high}{steps}")
        try:
            node.SetValue(value)
        except self._genicam.GenericException as exc:
            raise HardwareError(f"{self._what()}: {name} cannot be {value!r}: {exc}") from exc
