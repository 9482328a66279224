"""The operator's web console: a local-site service serving a page that shows the cameras,
the taught path, the link's health and every service's answer, and sends the operator's
clicks and buttons as the same Zenoh messages the scripted operators send.

    config.py    ConsoleConfig (host, port, cameras, timeouts)
    inbound.py   the browser's JSON requests, validated into farside messages
    feeds.py     newest-only JPEG feeds (camera colour, AR preview), subscribed while watched
    page.py      one open page: its websocket, its video (one frame in flight), its figures
    view.py      what the console knows from Zenoh (path, registration, health, liveliness, arm)
    actions.py   requests sent on to the services (PathEdit, TeachCommand, StopRequest, ...)
    teleop.py    direct teleoperation: the holder's held keys and jog buttons as cmd_vel and arm targets
    lease.py     the control lease: one page of one session moves the robot, the others watch
    jog.py       arm jog steps (joint, tool in the base frame) stopped at the limits and the reach
    server.py    the aiohttp app (page, websocket) and the service's main
    static/      the page: index.html, console.js (image, taught path, health), task.js (pick and
                 place, base route map), teleop.js (drive, jog, control), console.css
"""
