"""Per-drone asyncio controllers flying ConsMAC policies over MAVLink and a limited-range link."""
