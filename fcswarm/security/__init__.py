"""Who may do what: per-process credentials and certificates, the router's ACL generated from
the graph, and the operator's signature on served scenarios.
"""
