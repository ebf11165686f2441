"""Errors raised by the kit. Each message names the site, consumer, file or field at fault."""


class FQError(ValueError):
    """Base class for the kit's input errors."""


class SiteError(FQError):
    """A site or one of its consumers is malformed (shape, bits, clip ratio, transform)."""


class FoldConsistencyError(FQError):
    """Consumers of one site disagree on transform, bits or clip ratio (Prop. 1)."""


class CalibrationError(FQError):
    """Calibration statistics are missing, empty or non-finite."""


class KernelUnavailableError(RuntimeError):
    """A quantized module needs a native kernel that is not built or not loadable."""


class KernelTuningError(FQError):
    """A measured kernel dispatch table (fq/kernel_tuning/*.json) is malformed."""
