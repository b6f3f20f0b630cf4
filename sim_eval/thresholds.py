"""Thresholds of the physical-plausibility metrics, each with the source of its default."""
from __future__ import annotations

import dataclasses

from avatarposer.data.contact import ContactRule

from avatarposer.config import check_numbers


@dataclasses.dataclass(frozen=True)
class Thresholds:
    """Thresholds of :func:`sim_eval.metrics.plausibility_metrics` (metres, seconds).

    Attributes:
        contact_height: a foot geom is in contact when its lowest point (the
            sole) is below this height [m]: 5 mm, ``penetration_tolerance``, the
            band PhysDiff's Penetrate and Float treat as on the floor. A swing
            foot passes the floor at its minimum toe clearance, 1.29 +- 0.45 cm
            at about 4.6 m/s (Winter, "Foot trajectory in human gait", Physical
            Therapy 1992), and a heel comes in for heel strike a few mm up at
            2-3 m/s (Bandai elderly walks): a wider band counts those passes as
            contacts that skate at metres per second (with 1 cm, clean Bandai
            walks at 30 fps skated 3-20 cm/s on average; with GMD's 5 cm on the
            SMPL toe joint, Karunratanakul et al. ICCV 2023, more).
        contact_speed: a foot geom in that band is in contact only while its
            lowest point moves vertically slower than this [m/s] between two
            frames. A sole on the floor cannot move vertically; one that comes
            down or lifts off faster is landing or pushing off (heel strike,
            toe-off), not standing. 0.1 m/s is 3 mm per frame at 30 fps, while
            heels come down at 0.3-0.5 m/s in the Bandai walks.
        contact_window: a contact lasts at least this long [s] (``round(window
            * fps)`` frame pairs, at least one), and skating is the slip over
            such a window: the horizontal displacement of the sole's material
            point from the window's first frame to its last, over its duration.
            Standing takes longer than a foot brushing past the floor, and a
            sustained slide adds up over 0.1 s while 1 mm capture noise does not
            (per frame pair it reads 4 cm/s at 30 fps, over 0.1 s 1.4 cm/s).
        skate_speed: a contacting foot geom skates when its horizontal slip
            speed exceeds this [m/s]; 0.5 m/s is GMD's 2.5 cm skid per frame at
            HumanML3D's 20 fps.
        penetration_tolerance: lowest body point below ``-penetration_tolerance``
            counts as ground penetration, above ``+penetration_tolerance`` as
            floating, and body-body contacts count as self-penetration only when
            deeper than it (shallower is skin touching) [m]. 5 mm, the tolerance
            of PhysDiff's Penetrate and Float (Yuan et al., ICCV 2023).
        support_height: points of body geoms lower than this [m] may carry ground
            reaction forces in the dynamic check. 2 cm, a few times MuJoCo's
            default contact softness, so a supporting foot may hover slightly.
            A point may carry force at frame t when it is this low at t-1, t or
            t+1: the finite-difference acceleration at t spans that window, so
            an impact between two frames (30 fps mocap) still finds its foot.
        residual_window: the root wrench a motion needs is averaged over this
            window [s] (frames t +- window/2) before the ground's share is
            removed, i.e. the residual is the momentum change over 0.1 s that
            gravity and the ground cannot explain. Per-frame finite-difference
            accelerations of 1 mm capture noise are +-0.25 g at 30 fps (noise
            x sqrt(6) x fps^2), more than the residuals sought; over 0.1 s they
            are a few hundredths of g. 0 gives the per-frame residual.
        friction: Coulomb friction coefficient of the ground reaction forces;
            1.0, MuJoCo's default sliding friction.
        free_fall: a frame whose lowest point floats (higher than
            ``penetration_tolerance``) is flight, not floating, when the centre
            of mass accelerates downward by more than this fraction of g: a
            running stride's ballistic flight, not a hovering body. 0.5 g splits
            the two with margin for 30 fps finite differences.
    """

    contact_height: float = 0.005
    contact_speed: float = 0.1
    contact_window: float = 0.1
    skate_speed: float = 0.5
    penetration_tolerance: float = 0.005
    support_height: float = 0.02
    residual_window: float = 0.1
    friction: float = 1.0
    free_fall: float = 0.5

    def __post_init__(self):
        check_numbers(self, strict=False)

    @property
    def contact_rule(self) -> ContactRule:
        """The toolkit's contact rule (:class:`avatarposer.data.contact.ContactRule`) with these values, as the
        metrics' contact windows use it: ``contact_height`` and ``contact_speed`` in and out (no
        hysteresis), the speed vertical. Tighter than the pipeline's and the clean-up's rules (3 cm,
        horizontal speed): those find feet to hold or pin, this one decides which feet are *measured*
        for skating, and a band wider than the penetration tolerance counts swing feet passing the
        floor as contacts that skate (see ``contact_height``). The minimum duration is
        ``contact_window``, applied as windows of frame pairs (:func:`sim_eval.metrics.contact_windows`)."""
        return ContactRule(plant_height=self.contact_height, plant_speed=self.contact_speed,
                           release_height=self.contact_height, release_speed=self.contact_speed,
                           speed_axis="vertical")
