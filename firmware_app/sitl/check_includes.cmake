# Which planner.h did each source include? Reads the dependency files that the
# compiler wrote (-MD) for this very build of cf2 and fails the build when the
# firmware's high-level commander saw the app's planner.h or the app saw the
# firmware's. Run by CMakeLists.txt before each link of cf2:
#
#   cmake -DBUILD_DIR=... -DFIRMWARE_PLANNER_H=... -DAPP_PLANNER_H=... -P check_includes.cmake
#
# Each checked source and the header it must (and must not) include:
#   firmware  src/modules/src/crtp_commander_high_level.c, src/modules/src/planner.c,
#             compiled as cf2 compiles them (target nanonav_firmware_planner_probe)
#             -> src/modules/interface/planner.h
#   app       firmware_app/{app_main,planner,sm}.c -> firmware_app/planner.h
#             (nav_protocol.c includes no planner.h at all; it must not see the firmware's)
cmake_minimum_required(VERSION 3.19)

foreach(var BUILD_DIR FIRMWARE_PLANNER_H APP_PLANNER_H)
  if(NOT DEFINED ${var})
    message(FATAL_ERROR "check_includes.cmake: -D${var}=... is required")
  endif()
endforeach()
file(REAL_PATH "${FIRMWARE_PLANNER_H}" FIRMWARE_PLANNER_H)
file(REAL_PATH "${APP_PLANNER_H}" APP_PLANNER_H)

# The headers named in one dependency file, as real paths.
function(read_depfile depfile out)
  file(READ "${depfile}" text)
  string(REPLACE "\\\n" " " text "${text}")
  string(REGEX REPLACE "[ \t\r\n]+" ";" tokens "${text}")
  set(headers "")
  foreach(token IN LISTS tokens)
    if(token MATCHES "\\.h$")
      if(NOT IS_ABSOLUTE "${token}")
        set(token "${BUILD_DIR}/${token}")
      endif()
      file(REAL_PATH "${token}" token)
      list(APPEND headers "${token}")
    endif()
  endforeach()
  set(${out} "${headers}" PARENT_SCOPE)
endfunction()

# target dir, source name, header required ("" = none), header forbidden
function(check target source required forbidden)
  file(GLOB_RECURSE depfiles "${BUILD_DIR}/*.o.d")
  string(REPLACE "." "\\." escaped "${source}")
  list(FILTER depfiles INCLUDE REGEX "/${target}\\.dir/(.*/)?${escaped}\\.o\\.d$")
  list(LENGTH depfiles n)
  if(NOT n EQUAL 1)
    message(FATAL_ERROR
      "include check: expected one dependency file of ${target}'s ${source}, found ${n}: "
      "${depfiles}")
  endif()
  read_depfile("${depfiles}" headers)
  if(required AND NOT required IN_LIST headers)
    message(FATAL_ERROR "include check: ${target}'s ${source} did not include ${required}")
  endif()
  if(forbidden IN_LIST headers)
    message(FATAL_ERROR "include check: ${target}'s ${source} included ${forbidden}")
  endif()
  message(STATUS "include check: ${target} ${source}: ok")
endfunction()

set(probe nanonav_firmware_planner_probe)
check(${probe} crtp_commander_high_level.c "${FIRMWARE_PLANNER_H}" "${APP_PLANNER_H}")
check(${probe} planner.c "${FIRMWARE_PLANNER_H}" "${APP_PLANNER_H}")
check(nanonav_app app_main.c "${APP_PLANNER_H}" "${FIRMWARE_PLANNER_H}")
check(nanonav_app planner.c "${APP_PLANNER_H}" "${FIRMWARE_PLANNER_H}")
check(nanonav_app sm.c "${APP_PLANNER_H}" "${FIRMWARE_PLANNER_H}")
check(nanonav_app nav_protocol.c "" "${FIRMWARE_PLANNER_H}")
