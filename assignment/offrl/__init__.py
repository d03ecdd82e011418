"""Offline-RL homework kit: filtered BC, AWR and IQL on a PointMaze trajectory-stitching task."""

__version__ = "0.1.0"


def _silence_gymnasium_robotics_notice() -> None:
    """gymnasium-robotics 1.4.2 prints a notice about its Adroit environments' rewards when first imported; the
    kit uses no Adroit environment. Dropped here, before any module of the kit can import gymnasium-robotics."""
    try:
        from farama_notifications import notifications
    except ImportError:
        return
    notifications.pop("gymnasium_robotics", None)


_silence_gymnasium_robotics_notice()
