"""Deployment files (Zenoh configurations, the router ACL, systemd units), shipped in the wheel
as the package data of ``lpvds.deploy``: ``lpvds deploy-files DIR`` copies them out,
``lpvds deploy-files --print NAME`` prints one."""
