"""The virtual CMM: the simulated machine behind ``cmmvision serve``.

:class:`~cmmvision.virtualcmm.cmm.VirtualCMM` executes the one motion model's
plan (:func:`cmmvision.motion.plan`) over time on the collision world and
answers 2504 on contact.  It is a :class:`~cmmvision.ippdme.server.Backend`:
the protocol plumbing (grammar, framing, sessions, queues) stays in
:mod:`cmmvision.ippdme`.  One module per concern:

* :mod:`~cmmvision.virtualcmm.cmm`: the class, session, csy and format commands;
* :mod:`~cmmvision.virtualcmm.state`: machine state, time, coordinate systems;
* :mod:`~cmmvision.virtualcmm.legs`: the trapezoid profile and motion legs;
* :mod:`~cmmvision.virtualcmm.tools`: tools and their parameter blocks;
* :mod:`~cmmvision.virtualcmm.contact`: collision geometry and travel limits;
* :mod:`~cmmvision.virtualcmm.moves`: Home, GoTo, AlignTool, jogging;
* :mod:`~cmmvision.virtualcmm.probing`: PtMeas and the scans;
* :mod:`~cmmvision.virtualcmm.properties`: tool selection and tool properties.
"""

from cmmvision.virtualcmm.cmm import VirtualCMM, default_machine

__all__ = ["VirtualCMM", "default_machine"]
