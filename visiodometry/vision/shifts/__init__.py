"""Sub-pixel image shifts between consecutive frames of one camera (phase correlation).

The paper (§2.1) estimates the translation between consecutive ground images with
normalised phase correlation (Kuglin and Hines, 1975) to the nearest pixel. This package
keeps the method and makes it sub-pixel, honest about its uncertainty and robust:

1. Each frame: the spectrum computed once (cv2's real transform), with the mean removed,
   and kept on the band of frequencies the weighting uses; a window (Hann by default, so
   the image edges do not correlate) applied to it in the frequency domain, where a
   periodic window is a short filter (3 taps for Hann) that costs far less than another
   transform, for each window the frame needs; whitened (phase normalisation of the
   cross-power spectrum is separable into the two frames); and the frame's shift
   information (outer products of the whitened image's gradient) summarised by its first
   moments.
2. Each pair: the weighted, phase-normalised cross-power spectrum
   ``Q = W(f) C(f) / |C(f)|``, ``C = F_b conj(F_a)``, with ``W`` a Gaussian in spatial
   frequency that suppresses the high frequencies where noise, blur and rotation destroy
   the phase.
3. The best sample of the correlation surface (the band's inverse transform) within
   ``max_shift_px`` of zero (or ``search_radius_px`` of a predicted shift): periodic
   textures and wrap-around cannot give a large wrong shift.
4. Newton's method maximises the band-limited correlation
   ``S(d) = Re sum_f Q(f) exp(+2 pi i f.d)`` at continuous ``d``, evaluated exactly in the
   frequency domain (no interpolation of the surface, no peak-shape assumption).
5. Covariance: a sandwich estimate ``H^-1 B H^-1`` from the per-frequency residual phases
   ``r_f = arg P(f) + 2 pi f.d``, with ``H`` the Hessian of ``S`` and ``B`` the covariance
   of its gradient, inflated for the correlation of neighbouring frequencies that the
   window causes.
6. The point the shift refers to: the estimate is the information-weighted average of
   the local displacement, so under rotation it is the displacement at the frames'
   information centroid ``point_px``, computed from the moments of step 1.

A frozen camera (a stalled driver repeating its last image) is flagged before any of this:
a live sensor's consecutive frames always differ by its noise (shot and read noise, at
least about 0.5 grey levels RMS at 8 bits, so a mean absolute difference of 0.4 or more),
even when the robot stands still; frames that are bit-identical, or differ by far less
than that, are a repeated image (:data:`FROZEN`).

Conventions: a shift ``[du, dv]`` (pixels, u right, v down) is the displacement of image
content from the previous frame to this one. Phase correlation is symmetric in its two
frames, so it measures the displacement of the ground point that is at ``point_px``
midway between the frames (the midpoint model of
``visiodometry.core.rig.Camera.shift_for_motion``, at that point).

The parts, one job each, behind this public face: ``_windows`` (the apodisation windows
as cosine series), ``_geometry`` (per frame-size constants: band, weighting, aligned
windows, search set), ``_spectra`` (frame check, transform, whitened spectrum and its
information, steps 1 and 6), ``_correlate`` (phase correlation of a pair, steps 2-3, with
its options record), ``_refine`` (Newton, the sandwich covariance and the window's pull,
steps 4-5), ``_tracker`` (:class:`ShiftTracker`, the frozen-camera test) and ``_paper``
(:func:`paper_integer_shift`, the paper's baseline).
"""

from visiodometry.vision.shifts._paper import paper_integer_shift
from visiodometry.vision.shifts._result import FROZEN, ShiftBatch, ShiftBatcher, ShiftEstimate
from visiodometry.vision.shifts._tracker import WINDOWS, ShiftTracker, estimate_shift

__all__ = [
    "FROZEN",
    "WINDOWS",
    "ShiftBatch",
    "ShiftBatcher",
    "ShiftEstimate",
    "ShiftTracker",
    "estimate_shift",
    "paper_integer_shift",
]
