"""Transport security for farside: certificates, Zenoh TLS configs and the remote site's ACL."""
