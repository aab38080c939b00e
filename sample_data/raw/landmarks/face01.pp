<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DataFileName name=""/>
 </DocumentData>
 <point x="7.463747" y="-99.204270" z="135.213553" active="1" name="chin"/>
 <point x="-18.068380" y="-47.449402" z="129.284922" active="1" name="mouth_left"/>
 <point x="30.024517" y="-42.131416" z="128.149046" active="1" name="mouth_right"/>
 <point x="6.933651" y="-5.341229" z="143.038768" active="1" name="nose_tip"/>
 <point x="-39.901809" y="24.070732" z="90.778323" active="1" name="left_eye_left"/>
 <point x="-12.550662" y="27.006729" z="104.171431" active="1" name="left_eye_right"/>
 <point x="4.223066" y="32.340333" z="113.094619" active="1" name="nose_bridge"/>
 <point x="20.085222" y="26.962209" z="104.632288" active="1" name="right_eye_left"/>
 <point x="50.328220" y="26.599436" z="88.474693" active="1" name="right_eye_right"/>
</PickedPoints>
