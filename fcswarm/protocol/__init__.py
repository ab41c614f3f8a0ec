"""What goes between processes: the key schema and system ids, the MAVLink 2 codec with the
project's dialect and signing, and the command bound bodies enforce.
"""
